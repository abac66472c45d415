"""Weight averaging of end-of-epoch weights (SWA, Izmailov et al. 2018): snapshots and their mean.

Only parameters are averaged; batch-norm running statistics of the mean weights are not the mean of
the statistics, so the averaged network is recalibrated by one pass over the data (`gsat.train`), and
its hypersphere is estimated afresh from it. The snapshots themselves are kept (GSATNet has ~12k
parameters, 50 kB each), so a resumed run whose `--epochs` moved the averaging window drops the ones
outside it and still averages exactly the epochs an uninterrupted run would.
"""

from __future__ import annotations

import copy

import torch


class WeightAverage:
    """End-of-epoch parameter snapshots (epoch -> name -> tensor) and their mean."""

    def __init__(self):
        self.snapshots: dict[int, dict[str, torch.Tensor]] = {}  # 0-based epoch -> parameters (float32, CPU)

    @property
    def epochs(self) -> list[int]:
        """The epochs held, in order."""
        return sorted(self.snapshots)

    @torch.no_grad()
    def add(self, net: torch.nn.Module, epoch: int) -> None:
        """Keep a copy of the network's current parameters as the snapshot of `epoch`."""
        params = {name: p.detach().float().cpu().clone() for name, p in net.named_parameters()}
        held = next(iter(self.snapshots.values()), None)
        if held is not None and set(held) != set(params):
            raise ValueError("WeightAverage.add: the network's parameters differ from the snapshots held")
        self.snapshots[int(epoch)] = params

    def keep_from(self, first_epoch: int) -> None:
        """Drop the snapshots of epochs before `first_epoch` (the averaging window moved)."""
        self.snapshots = {e: p for e, p in self.snapshots.items() if e >= first_epoch}

    @torch.no_grad()
    def mean(self) -> dict[str, torch.Tensor]:
        """The mean of every parameter over the snapshots (summed in float64, in epoch order)."""
        if not self.snapshots:
            raise RuntimeError("WeightAverage.mean: no weights were added")
        snaps = [self.snapshots[e] for e in self.epochs]
        return {name: (torch.stack([s[name].double() for s in snaps]).sum(0) / len(snaps)).float()
                for name in snaps[0]}

    @torch.no_grad()
    def averaged_copy(self, net: torch.nn.Module) -> torch.nn.Module:
        """A deep copy of `net` holding the mean parameters (buffers as in `net`: recalibrate its BN)."""
        mean = self.mean()
        out = copy.deepcopy(net)
        for name, p in out.named_parameters():
            p.copy_(mean[name].to(p.device, p.dtype))
        return out

    def state_dict(self) -> dict:
        """Checkpoint state: the snapshots by epoch."""
        return {"snapshots": {e: {k: v.clone() for k, v in p.items()} for e, p in self.snapshots.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Restore from `state_dict()` output."""
        self.snapshots = {int(e): {k: torch.as_tensor(v).float().clone() for k, v in p.items()}
                          for e, p in state["snapshots"].items()}
