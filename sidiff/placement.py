"""Initial x-y misalignments of the peg relative to the hole (paper Sec. IV-A, IV-B), in B's x-y [m].

Evaluation regions are numbered 1-8 counter-clockwise from +x: region r is the 45-degree sector
centred on the direction (r - 1) * 45 degrees. The trials of one region and distance are spread over
its sector (the simulation is deterministic: trials placed at one point would repeat one trial).
Training placements are uniform over the disk of radius ``max_offset``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["EVAL_DISTANCES", "EVAL_REGIONS", "region_offset", "evaluation_grid", "sample_offsets"]

EVAL_DISTANCES = (0.002, 0.003, 0.004, 0.005)
EVAL_REGIONS = tuple(range(1, 9))
_HALF_SECTOR = 22.5  # [deg]


def region_offset(region: int, distance: float, angle: float = 0.0) -> tuple[float, float]:
    """Offset (x, y) [m] of evaluation ``region`` (1-8) at ``distance`` [m] from the hole centre,
    ``angle`` [deg] off the region's centre direction (within the sector: |angle| <= 22.5)."""
    if region not in EVAL_REGIONS:
        raise ValueError(f"region must be one of 1..8, got {region!r}")
    if not (math.isfinite(distance) and distance >= 0.0):
        raise ValueError(f"distance must be a non-negative finite number [m], got {distance!r}")
    if not (math.isfinite(angle) and abs(angle) <= _HALF_SECTOR):
        raise ValueError(f"angle must lie within the region's sector, |angle| <= {_HALF_SECTOR} deg, got {angle!r}")
    ang = (region - 1) * math.pi / 4.0 + math.radians(angle)
    return (distance * math.cos(ang), distance * math.sin(ang))


def evaluation_grid(trials: int = 3, distances: tuple[float, ...] = EVAL_DISTANCES) -> torch.Tensor:
    """The protocol's placements: 8 regions x distances x trials, (8 * len(distances) * trials, 2) [m],
    ordered region-major, then distance, then trial (96 rows by default). Trial k of ``trials`` lies at
    the centre of the k-th of ``trials`` equal sub-sectors of the region (3 trials: -15, 0, +15 degrees
    off its centre direction; 1 trial: on it)."""
    if not (isinstance(trials, int) and trials >= 1):
        raise ValueError(f"trials must be a positive int, got {trials!r}")
    width = 2.0 * _HALF_SECTOR / trials
    angles = [-_HALF_SECTOR + (k + 0.5) * width for k in range(trials)]
    rows = [region_offset(r, d, a) for r in EVAL_REGIONS for d in distances for a in angles]
    return torch.tensor(rows, dtype=torch.float64)


def sample_offsets(n: int, max_offset: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """``n`` offsets uniform over the disk of radius ``max_offset`` [m], (n, 2) float64."""
    u = torch.rand(n, 2, generator=generator, dtype=torch.float64)
    r = max_offset * u[:, 0].sqrt()
    a = 2.0 * math.pi * u[:, 1]
    return torch.stack([r * a.cos(), r * a.sin()], dim=1)
