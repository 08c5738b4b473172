"""Initial x-y misalignments of the peg relative to the hole (paper Sec. IV-A, IV-B), in B's x-y [m].

Evaluation regions are numbered 1-8 counter-clockwise from +x: region r lies in the direction
(r - 1) * 45 degrees. Training placements are uniform over the disk of radius ``max_offset``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["EVAL_DISTANCES", "EVAL_REGIONS", "region_offset", "evaluation_grid", "sample_offsets"]

EVAL_DISTANCES = (0.002, 0.003, 0.004, 0.005)
EVAL_REGIONS = tuple(range(1, 9))


def region_offset(region: int, distance: float) -> tuple[float, float]:
    """Offset (x, y) [m] of evaluation ``region`` (1-8) at ``distance`` [m] from the hole centre."""
    if region not in EVAL_REGIONS:
        raise ValueError(f"region must be one of 1..8, got {region!r}")
    if not (math.isfinite(distance) and distance >= 0.0):
        raise ValueError(f"distance must be a non-negative finite number [m], got {distance!r}")
    ang = (region - 1) * math.pi / 4.0
    return (distance * math.cos(ang), distance * math.sin(ang))


def evaluation_grid(trials: int = 3, distances: tuple[float, ...] = EVAL_DISTANCES) -> torch.Tensor:
    """The protocol's placements: 8 regions x distances x trials, (8 * len(distances) * trials, 2) [m],
    ordered region-major, then distance, then trial (96 rows by default)."""
    rows = [region_offset(r, d) for r in EVAL_REGIONS for d in distances for _ in range(trials)]
    return torch.tensor(rows, dtype=torch.float64)


def sample_offsets(n: int, max_offset: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """``n`` offsets uniform over the disk of radius ``max_offset`` [m], (n, 2) float64."""
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64)
    r = max_offset * u[:, 0].sqrt()
    a = 2.0 * math.pi * u[:, 1]
    return torch.stack([r * a.cos(), r * a.sin()], dim=1)
