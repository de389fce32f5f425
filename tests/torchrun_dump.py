"""Run an algorithm script as `__main__` (under torchrun or plain python) and save what this rank
holds at the end: networks, optimisers, normalisers and its buffer, to DUMP_DIR/rank{RANK}.pt.
Used by tests/test_torchrun.py: python torchrun_dump.py SCRIPT.py DUMP_DIR [script flags]."""
import os
import runpy
import sys

import torch

script, dump_dir, *argv = sys.argv[1:]
sys.argv = [script, *argv]
final = runpy.run_path(script, run_name="__main__")
names = ["actor", "critic", "actor_target", "critic_target", "actor_optimizer", "critic_optimizer",
         "obs_norm", "goal_norm", "buffer"]
state = {name: final[name].state_dict() for name in names}
state["rank"] = int(os.environ.get("RANK", 0))
torch.save(state, os.path.join(dump_dir, f"rank{state['rank']}.pt"))
