"""Check each given script's torchrun pieces on the ranks of a real process group (gloo), one script
after the other in one launch. The group is joined once, by the first script's `init_distributed` (the
function is one of the pieces the scripts share byte for byte, tests/test_shared_pieces.py; a second
group made in the same processes after the first was destroyed failed to connect), and left at the end.
Each rank can rebuild every rank's data from its seed, so each checks the collective results against
the single-process answer itself; exit 0 means every check passed on this rank.
Used by tests/test_torchrun.py: torchrun --nproc-per-node 2 torchrun_pieces.py SCRIPT.py [SCRIPT.py ...]"""
import importlib.util
import os
import sys

import numpy as np
import torch


def data(r):
    return np.random.default_rng(r).normal(3.0 * r, 1.0 + r, (50 + 7 * r, 5))


def check(m, rank, world_size):
    assert m.distributed()

    # normaliser: statistics of all ranks' data together, equal on every rank
    norm = m.Normalizer(5)
    norm.update(data(rank))
    together = np.clip(np.concatenate([data(r) for r in range(world_size)]), -200, 200)  # by hand: no collective
    assert isinstance(norm.count, int) and norm.count == len(together)
    np.testing.assert_allclose(norm.sum, together.sum(0), rtol=1e-12)
    np.testing.assert_allclose(norm.sumsq, (together**2).sum(0), rtol=1e-12)
    np.testing.assert_allclose(norm.mean, together.mean(0), rtol=1e-12)
    np.testing.assert_allclose(norm.std, np.maximum(together.std(0), 0.01), rtol=1e-9)

    # broadcast_parameters: rank 0's initial networks everywhere
    torch.manual_seed(rank)
    net = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    m.broadcast_parameters(net)
    torch.manual_seed(0)
    reference = torch.nn.Sequential(torch.nn.Linear(5, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2))
    for p, q in zip(net.parameters(), reference.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)

    # all_reduce_grads: the sum of every rank's gradient
    def grads(r):
        net.zero_grad()
        x = torch.as_tensor(data(r), dtype=torch.float32)
        net(x).pow(2).mean().backward()
        return [p.grad.clone() for p in net.parameters()]

    expected = [sum(parts) for parts in zip(*[grads(r) for r in range(world_size)])]
    grads(rank)
    m.all_reduce_grads(net)
    for p, e in zip(net.parameters(), expected):
        torch.testing.assert_close(p.grad, e, rtol=1e-6, atol=1e-7)

    # mean over ranks, rank 0's object, gathered states
    assert m.mean_over_ranks(float(rank)) == sum(range(world_size)) / world_size
    assert m.broadcast_object(f"name {rank}") == "name 0"
    gathered = m.gather_rank_states({"rank": rank, "x": torch.full((3,), float(rank))})
    if rank == 0:
        assert [state["rank"] for state in gathered] == list(range(1, world_size))
    else:
        assert gathered is None
    assert m.rank_seed(7, 0) == 7 and len({m.rank_seed(7, r) for r in range(4)}) == 4

    # drift check: silent when in step, exit code 2 on every rank when one parameter differs
    m.check_in_sync([net], "in the test")
    if rank == world_size - 1:
        with torch.no_grad():
            net[0].weight[0, 0] += 1e-6
    try:
        m.check_in_sync([net], "in the test")
    except SystemExit as e:
        assert e.code == 2
    else:
        raise AssertionError("check_in_sync missed a differing parameter")
    print(f"rank {rank}: {m.__name__}: all checks passed", file=sys.stderr)


def load(path):
    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], path)
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


modules = [load(path) for path in sys.argv[1:]]
rank, world_size = modules[0].init_distributed(modules[0].Args())
assert (rank, world_size) == (int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]))
for m in modules:
    check(m, rank, world_size)
modules[0].dist.destroy_process_group()
