"""Learned seeds against random seeds, end to end: iterations, success, latency, throughput.

One row per arm and target kind (iiwa7 position, iiwa7 pose, panda pose at ``panda_link8`` and
at ``panda_hand_tcp``, xarm7 pose) and method: ``lm`` from random seeds beside every learned
hybrid whose checkpoint exists under ``--ckpt-root``. For each: mean LM iterations and success
(< 1 mm and < 0.01 rad, within the limits) of one batched call, that call's time per target,
single-target latency (p50 / p99 / max of one `ikml.IK` call per target, predictor included) and
the predictor's training time (its checkpoint's ``train_time_s``). Then cuRobo's and PyRoki's
IK protocol (their ``benchmark/ik_benchmark.py``): Panda to ``panda_hand_tcp``, q uniform in
the URDF limits, one call per batch of 1, 10, 100, 1000 and 2000 poses, success < 5 mm and
< 0.05 rad, 98th-percentile errors, with their published 2000-pose times beside ours. Then the
time per target against batch size (1 ... ``--scale-max``), and (``--knn-rows``) knn_pose_lm
against the k-NN model's dataset rows. Everything runs quiet and again with a background
process burning one core; ratios are taken within a run.

    pip install -e '.[robots]'
    python benchmarks/bench_seeds.py --ckpt-root /tmp/iks --train --data small --quick  # minutes
    python benchmarks/bench_seeds.py --ckpt-root /tmp/iks --train --data paper         # ~1.5 h
    python benchmarks/bench_seeds.py --ckpt-root /tmp/iks                    # trained already

``--train`` fits each case's predictors first (pose: ``ffnn_pose``, ``knn_pose``; position:
``ffnn_fk`` with ``model.loss=refined``, ``tree``) with the stages' own train function.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from _common import core_hog, write_result

import ikml

TOL_MM = 1.0
ROT_TOL_DEG = math.degrees(0.01) * (1 - 1e-9)  # ikml's threshold is strict: < 0.01 rad
# arm/kind -> robot config overrides, target kind, (model, extra train overrides), hybrids
CASES = {
    "iiwa7-position": {
        "robot": [],
        "kind": "position",
        "models": [
            ("ffnn_fk", ["model.loss=refined", "model.hidden=[64,64]", "model.max_epochs=5"]),
            ("tree", []),
        ],
        "hybrids": {"nnfknr": {}, "dtnr": {}, "dtlm": {}},
        "base": "iiwa7",
    },
    "iiwa7-pose": {"robot": [], "base": "iiwa7", "kind": "pose"},
    "panda-pose": {"robot": [], "base": "panda", "kind": "pose"},
    "panda_tcp-pose": {
        "robot": ["robot.end_link=panda_hand_tcp", "robot.name=panda_tcp"],
        "base": "panda",
        "kind": "pose",
    },
    "xarm7-pose": {"robot": [], "base": "xarm7", "kind": "pose"},
}
POSE_MODELS = [("ffnn_pose", []), ("knn_pose", [])]
POSE_HYBRIDS = {
    "ffnn_pose_lm": {},  # 8 ranked heads, one at a time, best first (its config)
    "ffnn_pose_lm hand_on=1": {"stages.0.hand_on": 1},
    # the best two heads in lockstep (the config before seed rounds)
    "ffnn_pose_lm lockstep=2": {
        "stages.0.hand_on": 2,
        "stages.1.seeds_per_round": None,
        "stages.1.seed_round_iters": None,
    },
    "knn_pose_lm": {},
}
PUBLISHED_2000_MS = {"PyRoki (RTX 4090)": 29.8, "cuRobo (RTX 4090)": 50.3}
PROTOCOL_BATCHES = (1, 10, 100, 1000, 2000)


def _compose(primary: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir

    from ikml.registry import conf_dir

    with initialize_config_dir(str(conf_dir()), version_base="1.3"):
        return compose(primary, overrides=overrides)


def _robot(case: dict):
    from omegaconf import OmegaConf

    cfg = _compose("train", [f"robot={case['base']}", *case["robot"]])
    return ikml.load_robot(OmegaConf.to_container(cfg.robot, resolve=True))


def train_case(case: dict, data: str, root: Path) -> None:
    """Fit the case's predictors into ``root/checkpoints`` (the train stage's function)."""
    from omegaconf import open_dict

    from ikml.train import train

    for model, extra in case.get("models", POSE_MODELS):
        cfg = _compose("train", [f"robot={case['base']}", *case["robot"], f"data={data}",
                                 f"model={model}", "logger=none", "callbacks=none",
                                 "n_fitness_targets=20000", "trainer.enable_progress_bar=false",
                                 "torch_threads=1", *extra])  # fmt: skip
        with open_dict(cfg):
            cfg.paths.root_dir = str(root)
            cfg.paths.output_dir = str(root / "outputs" / "train" / f"{cfg.robot.name}-{model}")
        metrics = train(cfg)
        print(f"  trained {cfg.robot.name}/{model} on data={data} in "
              f"{metrics['train_time_s']:.0f} s", flush=True)  # fmt: skip


def _train_time_s(root: str | None, robot: str, hybrid: str) -> float | None:
    """The training time of the hybrid's predictor, from its checkpoint's meta.json."""
    model = {"nnfknr": "ffnn_fk", "dtnr": "tree", "dtlm": "tree", "knn_pose_lm": "knn_pose"}.get(
        hybrid.split()[0], "ffnn_pose"
    )
    try:
        meta = json.loads((Path(root or ".") / "checkpoints" / robot / model / "meta.json")
                          .read_text())  # fmt: skip
        return float(meta["metrics"]["train_time_s"])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def _targets(robot, kind: str, n: int, seed: int) -> np.ndarray:
    pose = robot.fk_pose(robot.sample_q(n, torch.Generator().manual_seed(seed)))
    return (pose[:, :3, 3] if kind == "position" else pose).numpy()


def _single_latencies_us(ik, targets: np.ndarray) -> np.ndarray:
    ik(targets[:1])  # warm: compiled kernels loaded, checkpoint read
    out = np.empty(targets.shape[0])
    for i in range(targets.shape[0]):
        one = targets[i : i + 1]
        start = time.perf_counter()
        ik(one, seed=i)
        out[i] = time.perf_counter() - start
    return out * 1e6


def _interleaved_latencies_us(iks: dict, targets: np.ndarray, rounds: int) -> dict:
    """One `ikml.IK` call per target and method, the methods taking turns on each target (and
    in a rotating order), over ``rounds`` passes: a machine whose speed drifts by tens of
    percent within minutes then slows every method alike, and the ratios stay true."""
    for ik in iks.values():
        ik(targets[:1])  # warm: compiled kernels loaded, checkpoint read
    names = list(iks)
    out = {k: np.empty(rounds * targets.shape[0]) for k in names}
    n = 0
    for _ in range(rounds):
        for i in range(targets.shape[0]):
            one = targets[i : i + 1]
            shift = n % len(names)
            for k in names[shift:] + names[:shift]:
                ik = iks[k]
                start = time.perf_counter()
                ik(one, seed=i)
                out[k][n] = time.perf_counter() - start
            n += 1
    return {k: v * 1e6 for k, v in out.items()}


def measure_case(name: str, case: dict, args, load: str) -> list[dict]:
    robot = _robot(case)
    methods = {"lm": {}, **case.get("hybrids", POSE_HYBRIDS)}
    batch = _targets(robot, case["kind"], args.batch, args.seed)
    single = batch[: args.n_single]
    iks = {}
    for label, options in methods.items():
        try:
            ik = ikml.IK(label.split()[0], robot=robot, tol_mm=TOL_MM, rot_tol_deg=ROT_TOL_DEG,
                         **options)  # fmt: skip
            ik(batch[:64])
        except ValueError as exc:  # no checkpoint for this arm
            print(f"  skip {label} on {name}: {str(exc)[:100]}")
            continue
        iks[label] = ik
    # each hybrid takes turns with lm on every target: drift cancels, and a pair's caches hold
    # little else (interleaving every method at once evicts each one's data, a net's 170 kB
    # of weights and a k-NN model's 100 MB of rows, between its calls)
    lats, pair_lm = {}, {}
    for label in iks:
        if label != "lm" or len(iks) == 1:
            pair = _interleaved_latencies_us({"lm": iks["lm"], label: iks[label]}, single,
                                             args.single_rounds)  # fmt: skip
            lats[label], pair_lm[label] = pair[label], pair["lm"]
            lats.setdefault("lm", pair["lm"])
    rows = []
    for label, ik in iks.items():
        best_s, out = math.inf, None
        for _ in range(args.repeats):
            start = time.perf_counter()
            out = ik(batch, seed=1)
            best_s = min(best_s, time.perf_counter() - start)
        lat = lats[label]
        row = {
            "case": name, "method": label, "load": load, "n": int(batch.shape[0]),
            "success_rate": float(out.success.mean()),
            "mean_iterations": float(out.iterations.mean()),
            "batch_us_per_target": best_s / batch.shape[0] * 1e6,
            "single_us_p50": float(np.percentile(lat, 50)),
            "single_us_p99": float(np.percentile(lat, 99)),
            "single_us_max": float(lat.max()),
            "lm_in_pair_us_p50": float(np.percentile(pair_lm.get(label, lat), 50)),
            "lm_in_pair_us_p99": float(np.percentile(pair_lm.get(label, lat), 99)),
            "train_time_s": None if label == "lm" else _train_time_s(
                args.ckpt_root, robot.name, label),
        }  # fmt: skip
        rows.append(row)
        print(f"  [{name} {load}] {label:24s} success={row['success_rate']:.4f} "
              f"iters={row['mean_iterations']:5.2f} batch={row['batch_us_per_target']:7.1f} us "
              f"single p50={row['single_us_p50']:7.1f} p99={row['single_us_p99']:7.1f} "
              f"max={row['single_us_max']:8.1f} us", flush=True)  # fmt: skip
    return rows


def protocol(args, load: str) -> list[dict]:
    """cuRobo / PyRoki's IK benchmark: Panda to panda_hand_tcp, one call per batch. The solve
    stops at ``--stop-mm`` / ``--stop-rad`` (their p98 figures are far below the 5 mm / 0.05
    rad success threshold, so stopping at that threshold would not compare); success is then
    counted at 5 mm and 0.05 rad."""
    case = CASES["panda_tcp-pose"]
    robot = _robot(case)
    rows = []
    batches = [b for b in PROTOCOL_BATCHES if b <= args.protocol_max]
    for label in ("lm", "ffnn_pose_lm", "ffnn_pose_lm lockstep=2"):
        options = POSE_HYBRIDS.get(label, {})
        try:
            ik = ikml.IK(label.split()[0], robot=robot, tol_mm=args.stop_mm,
                         rot_tol_deg=math.degrees(args.stop_rad), **options)  # fmt: skip
            ik(_targets(robot, "pose", 8, 99))
        except ValueError as exc:
            print(f"  skip {label} (protocol): {str(exc)[:100]}")
            continue
        for b in batches:
            targets = _targets(robot, "pose", b, args.seed + b)
            best_s, out = math.inf, None
            for _ in range(args.repeats):
                start = time.perf_counter()
                out = ik(targets, seed=1)
                best_s = min(best_s, time.perf_counter() - start)
            rot_rad = np.radians(out.rot_err_deg)
            ok = (out.err_mm < 5.0) & (rot_rad < 0.05)  # IK's q stay within the limits
            row = {
                "method": label, "load": load, "batch": b, "time_ms": best_s * 1e3,
                "success_rate": float(ok.mean()), "stopped_rate": float(out.success.mean()),
                "err_mm_p98": float(np.percentile(out.err_mm, 98)),
                "rot_err_rad_p98": float(np.percentile(rot_rad, 98)),
                "mean_iterations": float(out.iterations.mean()),
            }  # fmt: skip
            rows.append(row)
            print(f"  [protocol {load}] {label:24s} batch={b:5d} {row['time_ms']:8.2f} ms "
                  f"success={row['success_rate']:.4f} p98 {row['err_mm_p98']:.2e} mm "
                  f"{row['rot_err_rad_p98']:.2e} rad", flush=True)  # fmt: skip
    return rows


def scaling(args, load: str) -> list[dict]:
    """Time per target against batch size (1 ... ``--scale-max``), Panda to panda_hand_tcp,
    predictor included: ``lm`` beside the learned pose hybrids."""
    case = CASES["panda_tcp-pose"]
    robot = _robot(case)
    sizes = [b for b in (1, 10, 100, 1000, 10**4, 10**5, 10**6) if b <= args.scale_max]
    rows = []
    for label in ("lm", "ffnn_pose_lm", "knn_pose_lm"):
        try:
            ik = ikml.IK(label, robot=robot, tol_mm=TOL_MM, rot_tol_deg=ROT_TOL_DEG)
            ik(_targets(robot, "pose", 8, 98))
        except ValueError as exc:
            print(f"  skip {label} (scaling): {str(exc)[:100]}")
            continue
        for b in sizes:
            targets = _targets(robot, "pose", b, args.seed + 7 * b)
            reps = 50 if b == 1 else 2 if b < 10**5 else 1
            times = []
            for r in range(reps):
                start = time.perf_counter()
                out = ik(targets, seed=r)
                times.append(time.perf_counter() - start)
            row = {"method": label, "load": load, "batch": b,
                   "us_per_target": float(np.median(times) if b == 1 else min(times)) / b * 1e6,
                   "success_rate": float(out.success.mean()),
                   "mean_iterations": float(out.iterations.mean())}  # fmt: skip
            rows.append(row)
            print(f"  [scaling {load}] {label:14s} batch={b:8d} {row['us_per_target']:8.2f} "
                  f"us/target success={row['success_rate']:.4f}", flush=True)  # fmt: skip
    return rows


def knn_rows(args, load: str) -> list[dict]:
    """``knn_pose_lm`` against the k-NN model's dataset rows (``--knn-rows``): the paper's
    grid subsampled (``data.max_rows``), a model per size under ``--ckpt-root`` (fitted on
    first use), Panda to panda_hand_tcp."""
    from omegaconf import open_dict

    from ikml.train import train

    case = CASES["panda_tcp-pose"]
    robot = _robot(case)
    root = Path(args.ckpt_root)
    targets = _targets(robot, "pose", args.batch, args.seed)
    out_rows = []
    for n in (int(v) for v in args.knn_rows.split(",") if v):
        label = f"knn_pose_r{n}"
        if not (root / "checkpoints" / robot.name / label / "meta.json").exists():
            cfg = _compose("train", [f"robot={case['base']}", *case["robot"], "data=paper",
                                     f"data.name=paper_r{n}", f"data.max_rows={n}",
                                     "model=knn_pose", f"label={label}", "logger=none",
                                     "callbacks=none", "n_fitness_targets=2000"])  # fmt: skip
            with open_dict(cfg):
                cfg.paths.root_dir = str(root)
                cfg.paths.output_dir = str(root / "outputs" / "train" / f"{robot.name}-{label}")
            train(cfg)
        ik = ikml.IK("knn_pose_lm", robot=robot, tol_mm=TOL_MM, rot_tol_deg=ROT_TOL_DEG,
                     **{"stages.0.name": label})  # fmt: skip
        ik(targets[:8])
        start = time.perf_counter()
        res = ik(targets, seed=1)
        batch_s = time.perf_counter() - start
        lat = _single_latencies_us(ik, targets[: args.n_single])
        row = {"rows": n, "load": load, "batch_us_per_target": batch_s / len(targets) * 1e6,
               "single_us_p50": float(np.percentile(lat, 50)),
               "success_rate": float(res.success.mean()),
               "mean_iterations": float(res.iterations.mean())}  # fmt: skip
        out_rows.append(row)
        print(f"  [knn rows {load}] rows={n:8d} batch={row['batch_us_per_target']:7.1f} us "
              f"single p50={row['single_us_p50']:7.1f} us iters={row['mean_iterations']:.2f} "
              f"success={row['success_rate']:.4f}", flush=True)  # fmt: skip
    return out_rows


def _ratios(rows: list[dict]) -> None:
    """Each hybrid against lm of the same case and load: iterations, p50, p99, throughput."""
    by = {(r["case"], r["load"], r["method"]): r for r in rows}
    for r in rows:
        base = by.get((r["case"], r["load"], "lm"))
        if base is None or r["method"] == "lm":
            continue
        r["iterations_x_fewer"] = base["mean_iterations"] / max(r["mean_iterations"], 1e-9)
        # against lm timed in turns with this method, target by target
        r["p50_vs_lm"] = r["single_us_p50"] / r["lm_in_pair_us_p50"]
        r["p99_vs_lm"] = r["single_us_p99"] / r["lm_in_pair_us_p99"]
        r["throughput_vs_lm"] = base["batch_us_per_target"] / r["batch_us_per_target"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default=",".join(CASES), help=f"of {list(CASES)}")
    parser.add_argument("--ckpt-root", default=None, help="IKML_ROOT with checkpoints/<arm>/")
    parser.add_argument("--train", action="store_true", help="fit the predictors first")
    parser.add_argument("--data", default="paper", choices=["small", "paper"])
    quick = "one arm (panda_tcp pose), 200 targets, 50 single, protocol batches to 100"
    parser.add_argument("--quick", action="store_true", help=quick)
    parser.add_argument("--batch", type=int, default=1000, help="targets per case")
    parser.add_argument("--n-single", type=int, default=300, help="targets timed one by one")
    parser.add_argument("--single-rounds", type=int, default=3, help="passes over them")
    parser.add_argument("--protocol-max", type=int, default=2000, help="largest protocol batch")
    parser.add_argument("--stop-mm", type=float, default=1e-3, help="protocol: solve to [mm]")
    parser.add_argument("--stop-rad", type=float, default=1e-5, help="protocol: solve to [rad]")
    parser.add_argument("--repeats", type=int, default=3, help="batched calls timed (best)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-hog", action="store_true", help="skip the runs with a core hog")
    parser.add_argument("--scale-max", type=int, default=10**5, help="largest scaling batch")
    parser.add_argument("--knn-rows", default="", help="k-NN dataset sizes, e.g. 10000,100000")
    parser.add_argument("--no-cases", action="store_true", help="only protocol/scaling/knn")
    parser.add_argument("--no-protocol", action="store_true", help="skip the protocol")
    parser.add_argument("--out", default="outputs/benchmarks/bench_seeds.json")
    args = parser.parse_args()
    names = args.cases.split(",")
    if args.quick:
        names, args.batch, args.n_single, args.protocol_max = ["panda_tcp-pose"], 200, 50, 100
        args.scale_max = min(args.scale_max, 1000)
    if args.knn_rows and not args.ckpt_root:
        parser.error("--knn-rows needs --ckpt-root (where the k-NN models go)")
    unknown = sorted(set(names) - set(CASES))
    if unknown:
        parser.error(f"unknown cases {unknown}; choose from {list(CASES)}")
    if args.ckpt_root:
        os.environ["IKML_ROOT"] = args.ckpt_root
    if args.train:
        if not args.ckpt_root:
            parser.error("--train needs --ckpt-root (where the checkpoints go)")
        for name in names:
            train_case(CASES[name], args.data, Path(args.ckpt_root))

    rows, proto, scale, knn = [], [], [], []
    for load in ("quiet",) if args.no_hog else ("quiet", "hog"):
        with core_hog(load == "hog"):
            for name in [] if args.no_cases else names:
                rows += measure_case(name, CASES[name], args, load)
            if not args.no_protocol:
                proto += protocol(args, load)
            scale += scaling(args, load)
            if args.knn_rows:
                knn += knn_rows(args, load)
    _ratios(rows)

    head = (f"{'case':15s} {'method':24s} {'load':5s} {'success':>8s} {'iters':>6s} "
            f"{'it x':>5s} {'batch us':>9s} {'thr x':>6s} {'p50 us':>8s} {'p50 x':>6s} "
            f"{'p99 us':>8s} {'p99 x':>6s} {'max us':>9s} {'train s':>8s}")  # fmt: skip
    print("\n" + head + "\n" + "-" * len(head))
    for r in rows:
        train_s = math.nan if r["train_time_s"] is None else r["train_time_s"]
        print(f"{r['case']:15s} {r['method']:24s} {r['load']:5s} {r['success_rate']:>8.4f} "
              f"{r['mean_iterations']:>6.2f} {r.get('iterations_x_fewer', math.nan):>5.2f} "
              f"{r['batch_us_per_target']:>9.1f} {r.get('throughput_vs_lm', math.nan):>6.2f} "
              f"{r['single_us_p50']:>8.1f} {r.get('p50_vs_lm', math.nan):>6.2f} "
              f"{r['single_us_p99']:>8.1f} {r.get('p99_vs_lm', math.nan):>6.2f} "
              f"{r['single_us_max']:>9.1f} {train_s:>8.0f}")  # fmt: skip
    print(
        "\ncuRobo/PyRoki protocol (Panda, panda_hand_tcp, < 5 mm and < 0.05 rad); published "
        "2000-pose times: " + ", ".join(f"{k} {v} ms" for k, v in PUBLISHED_2000_MS.items())
    )
    for r in proto:
        print(f"  {r['method']:24s} {r['load']:5s} batch={r['batch']:5d} {r['time_ms']:9.2f} ms "
              f"success={r['success_rate']:.4f} p98 {r['err_mm_p98']:.2e} mm "
              f"{r['rot_err_rad_p98']:.2e} rad")  # fmt: skip
    meta = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "seed": args.seed,
        "quick": bool(args.quick),
        "data": args.data if args.train else None,
        "success": f"< {TOL_MM} mm and < 0.01 rad, within the limits",
        "protocol_success": "< 5 mm and < 0.05 rad (cuRobo / PyRoki ik_benchmark.py), solved "
        f"to {args.stop_mm} mm and {args.stop_rad} rad",
        "published_2000_ms": PUBLISHED_2000_MS,
        "note": "it x: lm iterations over the method's; thr x: batched throughput over lm's; "
        "p50 x / p99 x: single-target latency over lm's, the two timed in turns per target; "
        "single: one ikml.IK call per target, predictor included",
    }
    out = Path(args.out)
    print("\ntime per target against batch size (panda_hand_tcp, predictor included)")
    for r in scale:
        print(f"  {r['method']:14s} {r['load']:5s} batch={r['batch']:8d} "
              f"{r['us_per_target']:8.2f} us/target success={r['success_rate']:.4f}")  # fmt: skip
    if knn:
        print("\nknn_pose_lm against the k-NN model's dataset rows")
        for r in knn:
            print(f"  rows={r['rows']:8d} {r['load']:5s} batch={r['batch_us_per_target']:7.1f} "
                  f"us/target single p50={r['single_us_p50']:7.1f} us "
                  f"iters={r['mean_iterations']:.2f}")  # fmt: skip
    write_result(out, {"meta": meta, "rows": rows, "protocol": proto, "scaling": scale,
                            "knn_rows": knn})  # fmt: skip
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
