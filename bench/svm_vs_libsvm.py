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
(``max_points=LEARN_MAX_POINTS, near_fraction=0``; see :mod:`planshift.learning.protocol`).

Data sets: ``paper`` = ``tests/data/paper_boundary_12.npz`` (keys X (n, 3):
hand x, hand y, box q; d (n,) +1/-1) when it exists, split 70/30 stratified;
otherwise ``paper-synthetic``, the stand-in of
:func:`planshift.boundary.svm.synth.paper_like_boundary_data` (3,400 points: the paper's
3000 + 200 + 200 steps); ``synthetic-1000/3000/10000`` =
:func:`planshift.boundary.svm.synth.shell_data` (3-D, 10 % minority, noisy curved
boundary), each with a 20,000-point test set from another seed.

With ``--search`` (issue 13) it instead times the whole boundary fit with its automatic sigma
and nu -- ``BoundarySVM().fit`` -- against what a user would otherwise write:
scikit-learn's ``GridSearchCV(SVC(kernel="rbf", class_weight="balanced"),
scoring="balanced_accuracy")`` over the same grid (gamma = 1/sigma^2, C = nu) and the same
fold (a ``PredefinedSplit`` holding out exactly the points our search holds out), refit on
all training points, on our scaled features.  CPU time (``time.process_time``) of both,
alternating ``--repeats`` times; ``search_ratio`` is the median of ours / GridSearchCV.  Data
sets: ``paper`` and the boundaries of a model learned on the paper scene (``learned-<i>-<j>``,
seed ``--learn-seed``, its B_ij as the learn last fitted it, split 70/30 stratified), ours in
the configuration learning uses (``max_points=LEARN_MAX_POINTS, near_fraction=0``) and, for ``paper``, with
the defaults too.

Usage::

    PYTHONPATH=. python bench/svm_vs_libsvm.py [--repeats 5] [--datasets paper,synthetic-3000]
    PYTHONPATH=. python bench/svm_vs_libsvm.py --grid --datasets paper   # every (sigma, nu)
    PYTHONPATH=. python bench/svm_vs_libsvm.py --search --repeats 3       # vs GridSearchCV(SVC)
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
from planshift.learning.protocol import LEARN_MAX_POINTS  # noqa: E402

PAPER_NPZ = ROOT / "tests" / "data" / "paper_boundary_12.npz"
# The configuration learning uses (planshift.learning.protocol: its working-set cap, uniform
# subsampling), reported alongside the defaults as learn_*.
LEARN_KW = {"max_points": LEARN_MAX_POINTS, "near_fraction": 0.0}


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


def learned_boundaries(seed: int) -> list:
    """(label, X, d) of every boundary a default learn on the paper scene fits last."""
    import planshift.learning.protocol as protocol
    from planshift.cli.demo import stdout_to_stderr
    seen = {}
    orig = protocol._fit_boundary

    def record(disc, settings, seed_, modes, pusher, pushed, x, d, *rest, **kw):
        seen[(modes[0], modes[1])] = (np.array(x, float), np.array(d, float))
        return orig(disc, settings, seed_, modes, pusher, pushed, x, d, *rest, **kw)

    protocol._fit_boundary = record
    try:
        with stdout_to_stderr():
            protocol.learn("paper", seed=seed)
    finally:
        protocol._fit_boundary = orig
    return [(f"learned-{i}-{j}", X, d) for (i, j), (X, d) in sorted(seen.items())]


def run_search(label: str, X, d, Xt, dt, repeats: int, configs: dict, seed: int = 0) -> dict:
    """Our fit with automatic sigma, nu against GridSearchCV(SVC) on the same grid and fold."""
    from sklearn.model_selection import GridSearchCV, PredefinedSplit
    from planshift.boundary.svm.kernel import FeatureScaler
    from planshift.boundary.svm.selection import NU_GRID, SIGMA_GRID
    S = FeatureScaler.fit(X, "isotropic").transform(X)
    St = FeatureScaler.fit(X, "isotropic").transform(Xt)
    # our search's held-out points: the first draw of its Generator (select_hyperparameters)
    _, va = stratified_split(d, 0.25, np.random.default_rng(seed))
    test_fold = np.full(len(d), -1)
    test_fold[va] = 0
    grid = {"gamma": [1.0 / s**2 for s in SIGMA_GRID], "C": list(NU_GRID)}
    times = {k: [] for k in configs}
    times["gridsearch"] = []
    fitted = {}
    for _ in range(repeats):
        for name, kw in configs.items():
            c0 = time.process_time()
            fitted[name] = BoundarySVM(random_state=seed, **kw).fit(X, d)
            times[name].append(time.process_time() - c0)
        c0 = time.process_time()
        gs = GridSearchCV(SVC(kernel="rbf", class_weight="balanced"), grid, scoring="balanced_accuracy",
                          cv=PredefinedSplit(test_fold), refit=True, n_jobs=1).fit(S, d)
        times["gridsearch"].append(time.process_time() - c0)
    g = np.array(times["gridsearch"])
    row = {"dataset": label, "n": int(len(d)), "minority_fraction": round(float(np.mean(d == -1)), 4),
           "gridsearch_cpu_s": round(float(np.median(g)), 4),
           "gridsearch_bacc": round(balanced_accuracy(dt, gs.predict(St).astype(int)), 4),
           "gridsearch_sigma": round(float(gs.best_params_["gamma"]) ** -0.5, 3),
           "gridsearch_nu": gs.best_params_["C"]}
    for name in configs:
        row[f"{name}_cpu_s"] = round(float(np.median(times[name])), 4)
        row[f"{name}_search_ratio"] = round(float(np.median(np.array(times[name]) / g)), 2)
        row[f"{name}_bacc"] = round(balanced_accuracy(dt, fitted[name].predict(Xt)), 4)
        row[f"{name}_sigma_nu"] = [fitted[name].sigma_, fitted[name].nu_]
    row["repeats"] = repeats
    return row


def run_fixed_cpu(name: str, repeats: int, seed: int = 0) -> dict:
    """The fixed-(sigma, nu) fit of run(), timed in CPU seconds (the issue-13 ratio)."""
    label, X, d, Xt, dt = load_dataset(name)
    auto = BoundarySVM(random_state=seed).fit(X, d)
    sigma, nu = auto.sigma_, auto.nu_
    S = auto.scaler_.transform(X)
    ours_t, lib_t = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        BoundarySVM(sigma=sigma, nu=nu, random_state=seed).fit(X, d)
        ours_t.append(time.process_time() - c0)
        c0 = time.process_time()
        SVC(kernel="rbf", gamma=1.0 / sigma**2, C=nu, class_weight="balanced").fit(S, d)
        lib_t.append(time.process_time() - c0)
    return {"dataset": label, "fixed_sigma_nu": [sigma, nu], "ours_cpu_s": round(float(np.median(ours_t)), 4),
            "libsvm_cpu_s": round(float(np.median(lib_t)), 4),
            "fixed_ratio": round(float(np.median(np.array(ours_t) / np.array(lib_t))), 2), "repeats": repeats}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--datasets", default="paper,synthetic-1000,synthetic-3000,synthetic-10000")
    ap.add_argument("--grid", action="store_true",
                    help="instead: ours and libsvm at every (sigma, nu) of the search grid")
    ap.add_argument("--search", action="store_true",
                    help="instead: our automatic sigma, nu + fit against GridSearchCV(SVC), CPU time")
    ap.add_argument("--learn-seed", type=int, default=0, help="seed of the learned model (--search)")
    args = ap.parse_args(argv)
    if args.search:
        learn_cfg = dict(LEARN_KW)
        _, X, d, Xt, dt = load_dataset("paper")
        print(json.dumps(run_fixed_cpu("paper", args.repeats)), flush=True)
        # ours_learn_exact: the working-set OSQP ranking the Nystroem one replaced (same run)
        exact_cfg = {**learn_cfg, "search": "exact"}
        print(json.dumps(run_search("paper", X, d, Xt, dt, args.repeats,
                                    {"ours_default": {}, "ours_learn": learn_cfg,
                                     "ours_learn_exact": exact_cfg})), flush=True)
        for label, X, d in learned_boundaries(args.learn_seed):
            tr, te = stratified_split(d, 0.3, np.random.default_rng(12))
            if min(np.sum(d[tr] == -1), np.sum(d[te] == -1)) < 5:
                print(json.dumps({"dataset": label, "n": int(len(d)), "skipped": "too few mode-j points"}))
                continue
            print(json.dumps(run_search(label, X[tr], d[tr], X[te], d[te], args.repeats,
                                        {"ours_learn": learn_cfg, "ours_learn_exact": exact_cfg})),
                  flush=True)
        return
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
