"""Our sparse GP (gpdp.gp.SparseGP) against GPJax's collapsed SGPR on the same Walker2d guidance data.

GPJax is not a dependency of gpdp; run this in its own environment (it needs only numpy, scipy, jax):

    python3 -m venv /tmp/gpjax-venv && /tmp/gpjax-venv/bin/pip install gpjax scipy
    PYTHONPATH=src /tmp/gpjax-venv/bin/python benchmarks/gp_library_compare.py \
        --dataset results/walker2d-v5-hours/dataset.npz --out results/gp-scale/library_compare.json

Data: the first 1000 states of each of the K best episodes (standardised with the dataset's mean / std, as the
guidance does) and the first action dimension as the target (GPJax's collapsed family is single-output; ours
shares one kernel across all action dimensions, timed with all six as well). The same inducing inputs (our
k-means) for both, held fixed. Three checks:
  1. the collapsed bound at the same hyper-parameters (our -sgpr_negative_bound vs gpjax collapsed_elbo);
  2. predictive mean and latent variance on held-out states (another episode) at those hyper-parameters;
  3. fitting: both start from the same hyper-parameters and run L-BFGS-B (scipy) on the bound; wall time and
     the bound reached.
Timings are wall-clock on whatever else the machine runs: run it alone.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import gpjax as gpx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from gpdp.data import OfflineDataset  # noqa: E402
from gpdp.gp import GPHyperparameters, SparseGP, kmeans_inducing, sgpr_negative_bound  # noqa: E402


def guidance_data(path: Path, episodes: int, points: int):
    ds = OfflineDataset.load(path)
    order = np.argsort(-ds.episode_returns(), kind="stable")
    mean = ds.observations.mean(0).astype(np.float64)
    std = np.where(ds.observations.std(0) > 1e-6, ds.observations.std(0), 1.0).astype(np.float64)
    train = [ds.episode(int(i)) for i in order[:episodes]]
    test = ds.episode(int(order[episodes]))
    x = np.concatenate([(e.observations[:points] - mean) / std for e in train])
    y = np.concatenate([e.actions[:points] for e in train]).astype(np.float64)
    xt = (test.observations[:500] - mean) / std
    return x, y, xt


def gpjax_model(hp: GPHyperparameters, z: np.ndarray, jitter: float):
    kernel = gpx.kernels.RBF(lengthscale=jnp.asarray(float(hp.lengthscale)), variance=jnp.asarray(hp.signal_variance))
    prior = gpx.gps.Prior(mean_function=gpx.mean_functions.Zero(), kernel=kernel, jitter=jitter)
    posterior = prior * gpx.likelihoods.Gaussian(obs_stddev=jnp.sqrt(hp.noise_variance))
    return posterior, jnp.asarray(z)


def elbo(posterior, z, data):
    q = gpx.variational_families.CollapsedVariationalGaussian(model=posterior, inducing_inputs=z)
    return gpx.objectives.collapsed_elbo(q, data)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--points", type=int, default=1000)
    ap.add_argument("--inducing", type=int, default=500)
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    x, y6, xt = guidance_data(args.dataset, args.episodes, args.points)
    y = y6[:, :1]
    z = kmeans_inducing(x, args.inducing, seed=0)
    hp = GPHyperparameters(0.01, 4.0, 3.5)  # near the Walker2d guidance fits (results/walker2d-v5-hours)
    jitter = 1e-6 * hp.signal_variance
    data = gpx.Dataset(X=jnp.asarray(x), y=jnp.asarray(y))
    theta = np.log([hp.noise_variance, hp.signal_variance, hp.lengthscale])
    res: dict = {"data": {"states": len(x), "episodes": args.episodes, "inducing": args.inducing,
                          "test_states": len(xt)}, "gpjax": gpx.__version__, "jax": jax.__version__}

    # 1. the bound at the same hyper-parameters
    ours = -sgpr_negative_bound(theta, x, y, z, False, False, jitter=jitter)
    posterior, zj = gpjax_model(hp, z, jitter)
    theirs = float(elbo(posterior, zj, data))
    res["bound"] = {"ours": ours, "gpjax": theirs, "relative_difference": abs(ours - theirs) / abs(theirs)}

    # 2. predictions
    sp = SparseGP.from_data(x, y, z, hp, jitter=jitter)
    m_ours, v_ours = sp.predict(xt)
    q = gpx.variational_families.CollapsedVariationalGaussian(model=posterior, inducing_inputs=zj)
    dist = q.predict(jnp.asarray(xt), data)
    m_theirs, v_theirs = np.asarray(dist.mean).reshape(-1), np.asarray(dist.variance).reshape(-1)
    res["prediction"] = {"max_abs_mean_difference": float(np.max(np.abs(m_ours[:, 0] - m_theirs))),
                         "max_abs_variance_difference": float(np.max(np.abs(v_ours - v_theirs))),
                         "mean_range": [float(m_ours.min()), float(m_ours.max())],
                         "variance_range": [float(v_ours.min()), float(v_ours.max())]}

    # 3. fitting from the same start, inducing inputs fixed
    start = GPHyperparameters(0.05, 1.0, 2.0)
    t0 = time.perf_counter()
    fitted = SparseGP.fit(x, y, args.inducing, z=z, init=start, max_iter=args.max_iter)
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    fitted6 = SparseGP.fit(x, y6, args.inducing, z=z, init=start, max_iter=args.max_iter)
    t_ours6 = time.perf_counter() - t0

    posterior0, _ = gpjax_model(start, z, jitter)
    t0 = time.perf_counter()
    trained, history = gpx.fit_scipy(model=posterior0, objective=lambda p, d: -elbo(p, zj, d), train_data=data,
                                     max_iters=args.max_iter, verbose=False)
    t_theirs = time.perf_counter() - t0
    k = trained.prior.kernel
    val = gpx.parameters.val
    fitted_theirs = {"noise_variance": float(np.asarray(val(trained.likelihood.obs_stddev)) ** 2),
                     "signal_variance": float(np.asarray(val(k.variance))),
                     "lengthscale": float(np.asarray(val(k.lengthscale)))}
    res["fit"] = {
        "start": start.to_dict(),
        "ours": {"seconds": round(t_ours, 2), "bound": -fitted.nll, **fitted.hyper.to_dict()},
        "ours_all_6_outputs": {"seconds": round(t_ours6, 2), "bound": -fitted6.nll, **fitted6.hyper.to_dict()},
        "gpjax": {"seconds": round(t_theirs, 2), "bound": -float(history[-1]), "iterations": len(history) - 1,
                  **fitted_theirs},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
