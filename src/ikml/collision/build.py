"""`build_collision_model`: a robot's `CollisionModel` from its spec (`ikml.collision.spec` for
a URDF robot, `ikml.collision.dh` for a DH one): the sphere fits moved onto the carriers, the
bounding spheres, the pairs by rule, and the disk cache (``<root>/checkpoints/<robot>/collision/
<key>.npz``, keyed by the sources' digests and every option).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ikml.collision.dh import dh_spec
from ikml.collision.model import FORMAT, CollisionModel
from ikml.collision.spec import Spec, rigid_groups, sha256_hex, urdf_spec
from ikml.collision.spheres import fit_link
from ikml.collision.srdf import sample_pairs
from ikml.registry import valid_name

__all__ = ["build_collision_model"]

log = logging.getLogger(__name__)


def _folder_name(name: str) -> str:
    """``name`` as one path component (`ikml.registry.valid_name`); a derived robot's
    ``panda+tool1a2b`` becomes ``panda_tool1a2b`` (the file's key tells models apart)."""
    if valid_name(name):
        return name
    out = re.sub(r"[^A-Za-z0-9_-]", "_", name)[:100] or "_"
    return out if valid_name(out) else f"_{out[:99]}"


def _bounding(centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, float]:
    """A sphere enclosing spheres (centre, radius): the centre that minimises the largest
    |c_i - c| + r_i (Nelder-Mead from the centres' bounding-box middle), the radius exact."""
    from scipy.optimize import minimize

    f = lambda c: float(np.max(np.linalg.norm(centres - c, axis=1) + radii))  # noqa: E731
    x0 = 0.5 * (centres.min(0) + centres.max(0))
    if len(radii) == 1:
        return centres[0].copy(), float(radii[0])
    res = minimize(f, x0, method="Nelder-Mead", options={"xatol": 1e-7, "fatol": 1e-9})
    c = res.x if res.fun < f(x0) else x0
    return c, f(c) + 1e-12


def build_collision_model(
    robot,
    spheres_per_link: int | Mapping[str, int] | None = None,
    finger_values: Mapping[str, float] | None = None,
    srdf_path: str | os.PathLike | None = None,
    tol_m: float = 0.002,
    root: str | os.PathLike | None = None,
    *,
    use_srdf: bool = True,
    sample_srdf_defaults: bool = False,
    pair_samples: int = 10_000,
    seed: int = 0,
    config: str | os.PathLike | Mapping | None = None,
    cache: bool = True,
) -> CollisionModel:
    """The collision model of ``robot`` (see `ikml.collision.model`), from the disk cache when one
    matches.

    Args:
        robot: a `ikml.robot.Robot` from a URDF (``source["kind"] == "urdf"``) or a DH table
            (``"dh"``: bodies from ``conf/collision/<robot name>.yaml`` or ``config``).
        spheres_per_link: spheres per fitted link (an int for all, or ``{link: k}``); None:
            `ikml.collision.spheres.default_sphere_count` (4-12 by size and elongation).
        finger_values: ``{joint: value}`` [rad | m] for the movable joints held past the last
            movable joint of the chain (the fingers); default each joint's lower limit, mimic
            joints following their sources.
        srdf_path: the SRDF whose ``<disable_collisions>`` apply; None: looked up next to the
            URDF's folder (``use_srdf=False``: none, the sampling pass instead).
        sample_srdf_defaults: judge the SRDF's ``reason="Default"`` entries (pairs in contact
            at the default pose, not pairs that can never meet) by the sampling pass instead
            of disabling them. The Panda's link5 / link7 and link5 / hand are such pairs and
            do meet with the wrist folded (exact meshes: in 5-9 % of answers); with the
            default fit their spheres overlap in about a third of random configurations, so
            the default keeps MoveIt's rule until the wrist's fit is tighter.
        tol_m: every surface point of the collision geometry lies within ``tol_m`` of the
            spheres (`ikml.collision.spheres.fit_link`); a capsule's spheres overshoot it by at
            most ``tol_m``.
        root: the artefact root (``<root>/checkpoints/<robot>/collision/<key>.npz``); default
            ``$IKML_ROOT`` or the working directory (conf/paths).
        pair_samples, seed: the sampling pass without an SRDF; ``seed`` also seeds the fits.
        config: a DH robot's collision block (mapping or YAML file) instead of the conf file.
        cache: read and write the cache file.

    Raises:
        ValueError: a robot of another kind, a URDF changed since the robot was built, an
            unknown link or joint in the options, a collision mesh that cannot be found or
            loaded, a DH config sized for another table.
    """
    if not (isinstance(tol_m, int | float) and math.isfinite(tol_m) and tol_m > 0):
        raise ValueError(f"tol_m must be > 0 [m], got {tol_m!r}")
    if int(pair_samples) < 1:
        raise ValueError(f"pair_samples must be >= 1, got {pair_samples}")
    kind = robot.source.get("kind")
    if kind == "urdf":
        spec = urdf_spec(
            robot, spheres_per_link, finger_values or {}, srdf_path, use_srdf, tol_m, seed
        )
    elif kind == "dh":
        if spheres_per_link is not None or finger_values or srdf_path is not None:
            raise ValueError(
                "a DH robot's collision model comes from its config: spheres_per_link, "
                "finger_values and srdf_path do not apply"
            )
        spec = dh_spec(robot, config, tol_m)
    else:
        raise ValueError(
            f"robot {robot.name!r} of kind {kind!r}: collision models need a URDF or DH robot"
        )
    key_doc = {
        "format": FORMAT, "kind": kind, "robot": robot.name, "robot_hash": robot.hash,
        "source": {k: robot.source.get(k) for k in ("end_link", "root_link", "fixed_joints")},
        "tol_m": float(tol_m), "use_srdf": bool(use_srdf), "pair_samples": int(pair_samples),
        "sample_srdf_defaults": bool(sample_srdf_defaults),
        "seed": int(seed), **spec.key,
    }  # fmt: skip
    key = sha256_hex(json.dumps(key_doc, sort_keys=True, default=str))
    base = Path(root if root is not None else os.environ.get("IKML_ROOT") or ".")
    path = base / "checkpoints" / _folder_name(robot.name) / "collision" / f"{key[:16]}.npz"
    if cache and path.is_file():
        try:
            model = CollisionModel.load(path)
            if model.info.get("key") == key and model.robot_hash == robot.hash:
                model.info["path"] = str(path)
                return model
            log.warning("collision model %s does not match its key: rebuilt", path)
        except ValueError as exc:
            log.warning("collision model %s unreadable (%s): rebuilt", path, exc)
    model = _build(robot, spec, tol_m, seed, use_srdf, int(pair_samples), key, key_doc,
                   bool(sample_srdf_defaults))  # fmt: skip
    if cache:
        model.save(path)
        model.info["path"] = str(path)
    return model


def _build(robot, spec: Spec, tol_m, seed, use_srdf, pair_samples, key, key_doc,
           sample_defaults: bool = False) -> CollisionModel:  # fmt: skip
    t0 = time.perf_counter()
    carriers = [c for c in rigid_groups(robot) if c in {b["carrier"] for b in spec.bodies}]
    centres, radii, owner, bounds_c, bounds_r, fits = [], [], [], [], [], {}
    for i, b in enumerate(spec.bodies):
        fit = b.get("fit") or fit_link(b["geoms"], b.get("n"), tol_m=tol_m, seed=seed + i)
        c = fit.centers_m @ b["pose"][:3, :3].T + b["pose"][:3, 3]  # link -> carrier frame
        centres.append(c)
        radii.append(fit.radii_m)
        owner.append(np.full(len(fit.radii_m), i))
        bc, br = _bounding(c, fit.radii_m)
        bounds_c.append(bc)
        bounds_r.append(br)
        fits[b["name"]] = {"carrier": b["carrier"], **fit.info}
    names = [b["name"] for b in spec.bodies]
    groups = [b["group"] for b in spec.bodies]
    candidates, disabled = [], []
    counts = dict.fromkeys(("same_rigid_body", "adjacent", "srdf", "always", "never"), 0)
    # MoveIt's "Default" entries are pairs in contact at the default pose, not pairs that can
    # never meet (the Panda's link5 / link7 and link5 / hand do meet, wrist folded): with
    # sample_defaults they are left to the sampling pass, like every pair without an SRDF
    sampled_why = ("Default",) if sample_defaults else ()
    srdf = {frozenset((a, b)) for a, b, why in (spec.srdf or ()) if why not in sampled_why}
    default = {frozenset((a, b)) for a, b, why in (spec.srdf or ()) if why in sampled_why}
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            pair = frozenset((names[i], names[j]))
            rule = (
                "same_rigid_body" if groups[i] == groups[j]
                else "adjacent" if pair in spec.adjacent
                else "srdf" if pair in srdf
                else None
            )  # fmt: skip
            if rule is None:
                candidates.append((i, j))
            else:
                counts[rule] += 1
                disabled.append([names[i], names[j], rule])
    n_all = len(names) * (len(names) - 1) // 2
    common = {
        "robot_name": robot.name, "robot_hash": robot.hash, "body_names": names,
        "carriers": carriers,
        "carrier_of_body": [carriers.index(b["carrier"]) for b in spec.bodies],
        "world_exempt": [b["world_exempt"] for b in spec.bodies],
        "link_poses_m": np.array([b["pose"] for b in spec.bodies]).reshape(-1, 4, 4),
        "centers_m": np.concatenate(centres).reshape(-1, 3), "radii_m": np.concatenate(radii),
        "body_of_sphere": np.concatenate(owner).astype(np.int64),
        "bound_centers_m": np.array(bounds_c).reshape(-1, 3), "bound_radii_m": bounds_r,
    }  # fmt: skip
    pairs = np.array(candidates, dtype=np.int64).reshape(-1, 2)
    sampling = None
    sampled = np.array([spec.srdf is None or frozenset((names[i], names[j])) in default
                        for i, j in pairs], dtype=bool)  # fmt: skip
    if sampled.any():
        partial = CollisionModel(**common, pairs=pairs[sampled])
        ever, always = sample_pairs(partial, robot, pair_samples, seed)
        keep = np.ones(len(pairs), dtype=bool)
        for k, (i, j), e, a in zip(np.flatnonzero(sampled), pairs[sampled], ever, always):
            if not (e and not a):
                rule = "always" if a else "never"
                counts[rule] += 1
                disabled.append([names[i], names[j], rule])
                keep[k] = False
        pairs = pairs[keep]
        sampling = {"samples": pair_samples, "seed": seed, "pairs": int(sampled.sum())}
    counts = {"candidates": n_all, **counts, "checked": len(pairs)}
    info = {
        "key": key, "format": FORMAT, "kind": key_doc["kind"], "options": {
            k: key_doc[k] for k in ("tol_m", "use_srdf", "pair_samples", "seed")
        },
        "spheres_per_link": key_doc.get("spheres_per_link"),
        "srdf_entries": None if spec.srdf is None else len(spec.srdf),
        "pairs": counts, "disabled": disabled, "pair_sampling": sampling, "bodies": fits,
        "build_s": round(time.perf_counter() - t0, 3), **spec.info,
    }  # fmt: skip
    return CollisionModel(**common, pairs=pairs, info=info)
