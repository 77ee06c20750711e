"""Boundary SVM (LSVM dual via OSQP) against libsvm (scikit-learn SVC), same data, same kernel.

For each data set:

1. our hyperparameter search picks sigma and nu on the training part (timed
   separately as ``ours_select_s``);
2. both are then fitted with *that* sigma and nu on the same scaled features --
   ours ``BoundarySVM(sigma=s, nu=v)``, libsvm ``SVC(kernel="rbf", gamma=1/s**2,
   C=v, class_weight="balanced")`` (the paper's kernel exp(-|x-a|^2/sigma^2) is
   libsvm's with gamma = 1/sigma^2) -- alternating ours / libsvm ``--repeats``
   times so that machine load hits both alike;
3. balanced accuracy of both on held-out points.

One JSON line per data set: dataset, n, ours_s, libsvm_s (medians), ratio
(median over repeats of ours/libsvm of the same repeat), ours_bacc, libsvm_bacc,
plus sigma, nu, support-vector counts, our working-set report, and the same
three numbers (learn_s, learn_ratio, learn_bacc) for the configuration learning uses
(``max_points=1000, near_fraction=0``; see :mod:`planshift.learning.protocol`).

Data sets: ``paper`` = ``tests/data/paper_boundary_12.npz`` (keys X (n, 3):
hand x, hand y, box q; d (n,) +1/-1) when it exists, split 70/30 stratified;
otherwise ``paper-synthetic``, the stand-in of
:func:`planshift.boundary.svm.synth.paper_like_boundary_data` (3,400 points: the paper's
3000 + 200 + 200 steps); ``synthetic-1000/3000/10000`` =
:func:`planshift.boundary.svm.synth.shell_data` (3-D, 10 % minority, noisy curved
boundary), each with a 20,000-point test set from another seed.

Usage::

    PYTHONPATH=. python bench/svm_vs_libsvm.py [--repeats 5] [--datasets paper,synthetic-3000]
    PYTHONPATH=. python bench/svm_vs_libsvm.py --grid --datasets paper   # every (sigma, nu)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sklearn.svm import SVC  # noqa: E402  (benchmark-only dependency)

from planshift.boundary.svm.estimator import BoundarySVM  # noqa: E402
from planshift.boundary.svm.selection import balanced_accuracy, stratified_split  # noqa: E402
from planshift.boundary.svm.synth import paper_like_boundary_data, shell_data  # noqa: E402

PAPER_NPZ = ROOT / "tests" / "data" / "paper_boundary_12.npz"
# The configuration learning uses (planshift.learning.protocol: 1000 points, uniform
# subsampling), reported alongside the defaults as learn_*.
LEARN_KW = {"max_points": 1000, "near_fraction": 0.0}


def load_dataset(name: str):
    """(label, X_train, d_train, X_test, d_test) for a data-set name."""
    if name == "paper":
        if PAPER_NPZ.exists():
            with np.load(PAPER_NPZ) as z:
                X, d = np.asarray(z["X"], float), np.asarray(z["d"], float)
            tr, te = stratified_split(d, 0.3, np.random.default_rng(12))
            return "paper", X[tr], d[tr], X[te], d[te]
        X, d = paper_like_boundary_data(3400, seed=12)
        Xt, dt = paper_like_boundary_data(20000, seed=1012)
        return "paper-synthetic", X, d, Xt, dt
    if name.startswith("synthetic-"):
        n = int(name.split("-")[1])
        X, d = shell_data(n, seed=n)
        Xt, dt = shell_data(20000, seed=n + 1)
        return name, X, d, Xt, dt
    raise SystemExit(f"unknown data set {name!r}")


def run(name: str, repeats: int, seed: int = 0) -> dict:
    label, X, d, Xt, dt = load_dataset(name)
    t0 = time.perf_counter()
    auto = BoundarySVM(random_state=seed).fit(X, d)
    select_s = time.perf_counter() - t0
    sigma, nu = auto.sigma_, auto.nu_
    # libsvm sees exactly the features our kernel sees
    S, St = auto.scaler_.transform(X), auto.scaler_.transform(Xt)
    ours_t, learn_t, lib_t = [], [], []
    ours = learned = lib = None
    for _ in range(repeats):
        t = time.perf_counter()
        ours = BoundarySVM(sigma=sigma, nu=nu, random_state=seed).fit(X, d)
        ours_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        lib = SVC(kernel="rbf", gamma=1.0 / sigma**2, C=nu, class_weight="balanced").fit(S, d)
        lib_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        learned = BoundarySVM(sigma=sigma, nu=nu, random_state=seed, **LEARN_KW).fit(X, d)
        learn_t.append(time.perf_counter() - t)
    lib_t = np.array(lib_t)
    ratio = float(np.median(np.array(ours_t) / lib_t))
    return {
        "dataset": label, "n": int(len(d)),
        "ours_s": round(float(np.median(ours_t)), 4), "libsvm_s": round(float(np.median(lib_t)), 4),
        "ratio": round(ratio, 2),
        "ours_bacc": round(balanced_accuracy(dt, ours.predict(Xt)), 4),
        "libsvm_bacc": round(balanced_accuracy(dt, lib.predict(St).astype(int)), 4),
        "sigma": sigma, "nu": nu, "minority_fraction": round(float(np.mean(d == -1)), 4),
        "ours_select_s": round(select_s, 3), "ours_n_support": int(len(ours.dual_coef_)),
        "libsvm_n_support": int(lib.n_support_.sum()), "ours_reduction": ours.reduction_,
        "ours_osqp_iterations": int(ours.status_.iterations),
        # the same fit in the configuration learning uses
        "learn_s": round(float(np.median(learn_t)), 4),
        "learn_ratio": round(float(np.median(np.array(learn_t) / lib_t)), 2),
        "learn_bacc": round(balanced_accuracy(dt, learned.predict(Xt)), 4),
        "repeats": repeats,
    }


def run_grid(name: str, repeats: int, seed: int = 0):
    """Ours and libsvm at every (sigma, nu) of the search grid: is any pair fast for OSQP?"""
    from planshift.boundary.svm.selection import NU_GRID, SIGMA_GRID
    label, X, d, Xt, dt = load_dataset(name)
    for sigma in SIGMA_GRID:
        for nu in NU_GRID:
            ours_t, lib_t = [], []
            for _ in range(repeats):
                t = time.perf_counter()
                ours = BoundarySVM(sigma=sigma, nu=nu, random_state=seed).fit(X, d)
                ours_t.append(time.perf_counter() - t)
                S = ours.scaler_.transform(X)
                t = time.perf_counter()
                lib = SVC(kernel="rbf", gamma=1.0 / sigma**2, C=nu, class_weight="balanced").fit(S, d)
                lib_t.append(time.perf_counter() - t)
            St = ours.scaler_.transform(Xt)
            yield {
                "dataset": label, "sigma": sigma, "nu": nu,
                "ours_s": round(float(np.median(ours_t)), 4), "libsvm_s": round(float(np.median(lib_t)), 4),
                "ratio": round(float(np.median(np.array(ours_t) / np.array(lib_t))), 2),
                "ours_bacc": round(balanced_accuracy(dt, ours.predict(Xt)), 4),
                "libsvm_bacc": round(balanced_accuracy(dt, lib.predict(St).astype(int)), 4),
                "ours_osqp_iterations": int(ours.status_.iterations),
                "certified": bool(ours.reduction_["certified"]),
            }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--datasets", default="paper,synthetic-1000,synthetic-3000,synthetic-10000")
    ap.add_argument("--grid", action="store_true",
                    help="instead: ours and libsvm at every (sigma, nu) of the search grid")
    args = ap.parse_args(argv)
    if args.grid:
        for name in args.datasets.split(","):
            for row in run_grid(name.strip(), max(1, min(args.repeats, 3))):
                print(json.dumps(row), flush=True)
        return
    for name in args.datasets.split(","):
        reps = args.repeats if not name.endswith("10000") else max(1, min(args.repeats, 3))
        print(json.dumps(run(name.strip(), reps)), flush=True)


if __name__ == "__main__":
    main()
