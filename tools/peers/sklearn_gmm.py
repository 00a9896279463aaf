#!/usr/bin/env python3
"""Peer benchmark: scikit-learn's GaussianMixture (full covariances) on voxmix feature vectors.

voxmix's benchmark command runs this as a subprocess and parses the ONE JSON object it prints
on stdout (everything else goes to stderr). Usage:

    python3 tools/peers/sklearn_gmm.py --features F.npy --k K [--tol 1e-5] [--max-iter 500]
        [--n-init 1] [--reg-covar R] [--seed S]
        [--init-means M.npy --init-weights W.npy --init-covs C.npy]

F.npy is an (N, 2) float array of normalized feature vectors (SPEC §2); its dtype is kept
(float32 stays float32, as scikit-learn allows), so the fit sees exactly the benchmark's data.

What is measured (time.perf_counter, wall clock):
- seconds: GaussianMixture.fit(X) in full. This includes the initialisation (k-means when no
  init arrays are given, scikit-learn's default) and scikit-learn's one extra final E-step.
- iterations / converged: n_iter_ / converged_ of the best of n_init runs.
- seconds_per_iteration: seconds / iterations (so it includes the init cost spread over the
  iterations, as requested by the benchmark's definition).
- pass_seconds: one EM pass alone, median of 3 repeats of gm._e_step(X) + gm._m_step(X, log_resp)
  on a deep copy of the fitted model (the reported parameters are not touched).
- mean_loglik: gm.score(X), the exact mean log-likelihood per sample (natural log) under the
  final parameters — SPEC §3's log_likelihood_per_voxel when X holds all voxels.

Convergence: scikit-learn stops when the change of its lower bound — for GaussianMixture the
mean log-likelihood per sample — is below tol: the same quantity and test voxmix uses, so tol is
passed through unchanged.

Threads: BLAS/OpenMP thread pools are reported (threadpoolctl) but not changed. The environment
variable OPENBLAS_CORETYPE may be set on this machine (it selects OpenBLAS's kernels); this script
deliberately leaves it alone — the benchmark command may unset it for a fair number and should
say so in its report.
"""

import argparse
import copy
import json
import statistics
import sys
import time
import warnings

import numpy as np


def fail(msg):
    """Print a clear error on stderr and exit non-zero (no JSON on stdout)."""
    print(f"sklearn_gmm.py: error: {msg}", file=sys.stderr)
    sys.exit(2)


def load_array(path, what, ndim=None, shape_tail=None):
    try:
        with open(path, "rb") as f:
            if f.read(6) != b"\x93NUMPY":
                fail(f"{what} file {path} is not a .npy file (numpy.save format)")
        a = np.load(path, allow_pickle=False)
    except Exception as e:  # noqa: BLE001 - report any read failure with the file name
        fail(f"cannot read {what} file {path}: {e}")
    if ndim is not None and a.ndim != ndim:
        fail(f"{what} file {path}: expected a {ndim}-D array, got shape {a.shape}")
    if shape_tail is not None and tuple(a.shape[-len(shape_tail):]) != tuple(shape_tail):
        fail(f"{what} file {path}: expected trailing shape {shape_tail}, got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(np.float64)
    if not np.all(np.isfinite(a)):
        fail(f"{what} file {path}: contains NaN or infinite values")
    return a


def thread_info():
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return None
    return [
        {k: d.get(k) for k in ("user_api", "internal_api", "num_threads", "version",
                               "threading_layer", "architecture") if k in d}
        for d in threadpool_info()
    ]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--features", required=True, help="(N, 2) float .npy of feature vectors")
    p.add_argument("--k", type=int, required=True, help="number of components")
    p.add_argument("--tol", type=float, default=1e-5)
    p.add_argument("--max-iter", type=int, default=500)
    p.add_argument("--n-init", type=int, default=1)
    p.add_argument("--reg-covar", type=float, default=1e-6,
                   help="added to covariance diagonals (scikit-learn's default 1e-6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init-means", help="(K, 2) .npy")
    p.add_argument("--init-weights", help="(K,) .npy")
    p.add_argument("--init-covs", help="(K, 2, 2) .npy")
    a = p.parse_args()

    import sklearn
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    if a.k < 1:
        fail(f"--k must be >= 1, got {a.k}")
    if a.tol <= 0 or a.max_iter < 1 or a.n_init < 1 or a.reg_covar < 0:
        fail("--tol must be > 0, --max-iter and --n-init >= 1, --reg-covar >= 0")
    X = load_array(a.features, "features", ndim=2)
    if X.shape[1] != 2:
        fail(f"features file {a.features}: expected shape (N, 2), got {X.shape}")
    if X.shape[0] < a.k:
        fail(f"features file {a.features}: {X.shape[0]} samples < k = {a.k}")

    inits = [a.init_means, a.init_weights, a.init_covs]
    kw = {}
    if any(inits):
        if not all(inits):
            fail("give all three of --init-means, --init-weights, --init-covs, or none")
        m = load_array(a.init_means, "init-means", ndim=2, shape_tail=(2,))
        w = load_array(a.init_weights, "init-weights", ndim=1)
        c = load_array(a.init_covs, "init-covs", ndim=3, shape_tail=(2, 2))
        if not (m.shape[0] == w.shape[0] == c.shape[0] == a.k):
            fail(f"init arrays must all have k = {a.k} components: means {m.shape}, "
                 f"weights {w.shape}, covs {c.shape}")
        if np.any(w <= 0):
            fail(f"init-weights file {a.init_weights}: weights must be > 0")
        try:
            prec = np.linalg.inv(np.linalg.cholesky(c))  # checks SPD
            prec = np.einsum("kji,kjl->kil", prec, prec)  # inv(C) = L^-T L^-1
        except np.linalg.LinAlgError:
            fail(f"init-covs file {a.init_covs}: covariances must be symmetric positive definite")
        kw = dict(weights_init=w / w.sum(), means_init=m, precisions_init=prec,
                  # Everything is given, so the initial responsibilities scikit-learn computes
                  # anyway are discarded: use its cheapest method rather than k-means.
                  init_params="random_from_data")
    else:
        kw = dict(init_params="kmeans")

    gm = GaussianMixture(n_components=a.k, covariance_type="full", tol=a.tol,
                         max_iter=a.max_iter, n_init=a.n_init, reg_covar=a.reg_covar,
                         random_state=a.seed, **kw)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)  # reported as converged=false
        t0 = time.perf_counter()
        gm.fit(X)
        seconds = time.perf_counter() - t0

    passes = []
    probe = copy.deepcopy(gm)
    for _ in range(3):
        t0 = time.perf_counter()
        _, log_resp = probe._e_step(X)
        probe._m_step(X, log_resp)
        passes.append(time.perf_counter() - t0)

    mean_loglik = float(gm.score(X))
    out = {
        "peer": "scikit-learn",
        "version": sklearn.__version__,
        "numpy": np.__version__,
        "k": a.k,
        "n": int(X.shape[0]),
        "dtype": str(X.dtype),
        "init": "given" if any(inits) else "kmeans",
        "tol": a.tol,
        "reg_covar": a.reg_covar,
        "n_init": a.n_init,
        "seed": a.seed,
        "seconds": seconds,
        "iterations": int(gm.n_iter_),
        "converged": bool(gm.converged_),
        "seconds_per_iteration": seconds / max(int(gm.n_iter_), 1),
        "pass_seconds": statistics.median(passes),
        "mean_loglik": mean_loglik,
        "lower_bound": float(gm.lower_bound_),
        "threads": thread_info(),
        "weights": gm.weights_.tolist(),
        "means": gm.means_.tolist(),
        "covariances": gm.covariances_.tolist(),
    }
    json.dump(out, sys.stdout)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
