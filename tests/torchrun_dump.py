"""Run an algorithm script's `main` (under torchrun or plain python) and save what this rank holds
at the end: networks, optimisers, normalisers and its buffer, to DUMP_DIR/rank{RANK}.pt.
Used by tests/test_torchrun.py: python torchrun_dump.py SCRIPT.py DUMP_DIR [script flags]."""
import importlib.util
import os
import sys

import torch

script, dump_dir, *argv = sys.argv[1:]
sys.argv = [script, *argv]
spec = importlib.util.spec_from_file_location(os.path.basename(script)[:-3], script)
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
final = {}
finish = module.finish


def keep_and_finish(run, writer):  # the run's networks, optimisers, normalisers and own buffer at the end
    final.update(run.saved, **run.own)
    finish(run, writer)


module.finish = keep_and_finish
module.main(module.tyro.cli(module.Args))
names = ["actor", "critic", "actor_target", "critic_target", "actor_optimizer", "critic_optimizer",
         "obs_norm", "goal_norm", "buffer"]
state = {name: final[name].state_dict() for name in names}
state["rank"] = int(os.environ.get("RANK", 0))
torch.save(state, os.path.join(dump_dir, f"rank{state['rank']}.pt"))
