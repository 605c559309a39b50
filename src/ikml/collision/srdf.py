"""Which self-collision pairs a model leaves out beyond the rigid and adjacent ones: an SRDF's
``<disable_collisions>`` (MoveIt's), or, without one, the sampling pass that MoveIt's setup
assistant runs to write one (pairs always or never in collision over seeded random
configurations, judged on the sphere model).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import torch

from ikml.collision.model import CollisionModel

__all__ = ["CONTACT_M", "find_srdf", "parse_srdf", "sample_pairs"]

#: a pair that every sample of the sampling pass keeps closer than this [m] is "always in
#: collision" (disabled): the model's spheres overlap there by construction, not the links
CONTACT_M = 0.01


def sample_pairs(
    partial: CollisionModel, robot, samples: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(ever, always) per candidate pair of ``partial`` over ``samples`` seeded configurations
    uniform in the limits: ever in collision (a distance < 0), and always within `CONTACT_M`
    (a pair the spheres cannot hold apart, such as the links either side of an elbow whose
    housings overlap in the model: always "in contact" at the model's resolution)."""
    rng = np.random.default_rng(seed)
    lim = robot.limits.numpy()
    ever = np.zeros(len(partial.pairs), bool)
    always = np.ones(len(partial.pairs), bool)
    for start in range(0, samples, 2048):
        n = min(2048, samples - start)
        q = torch.as_tensor(lim[:, 0] + rng.random((n, robot.dof)) * (lim[:, 1] - lim[:, 0]))
        with torch.no_grad():
            d = partial.pair_distances(robot, q).numpy()
        ever |= (d < 0).any(0)
        always &= (d < CONTACT_M).all(0)
    return ever, always


def parse_srdf(path: Path) -> list[tuple[str, str, str]]:
    try:
        root = ET.fromstring(path.read_bytes())
    except ET.ParseError as exc:
        raise ValueError(f"SRDF {path} is not well-formed XML: {exc}") from None
    out = []
    for el in root.iter("disable_collisions"):
        a, b = el.get("link1"), el.get("link2")
        if a and b:
            out.append((a, b, el.get("reason") or ""))
    return out


def find_srdf(urdf_path: Path, robot_name: str) -> Path | None:
    folder = urdf_path.parent.parent / "srdf"
    for stem in dict.fromkeys([urdf_path.stem, robot_name]):
        cand = folder / f"{stem}.srdf"
        if stem and cand.is_file():
            return cand
    return None
