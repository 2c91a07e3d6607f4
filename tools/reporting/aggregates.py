"""rliable's aggregates: the IQM of a runs x envs array and the probability of improvement P(X > Y), each
with its stratified-bootstrap 95% CI (seeded, numpy's global state left as it was)."""

import contextlib

import numpy as np

MIN_SEEDS = 5  # fewer seeds: no IQM, no CI


BOOTSTRAP_REPS, BOOTSTRAP_SEED = 2000, 0


@contextlib.contextmanager
def bootstrap_seed():
    """rliable 1.2 resamples with numpy's global generator (it ignores random_state): seed it, restore it."""
    state = np.random.get_state()
    np.random.seed(BOOTSTRAP_SEED)
    try:
        yield
    finally:
        np.random.set_state(state)


def interquartile_mean(scores):
    """rliable's metrics.aggregate_iqm (scipy's trim_mean of the pooled values, 25% cut on each side) in
    numpy: rliable calls it once per resample, and scipy's overhead made it most of report.py's time."""
    x = np.sort(np.ravel(scores))
    cut = int(0.25 * len(x))
    return np.array([x[cut : len(x) - cut].mean()])


def iqm_ci(scores):
    """IQM of a runs x envs array (values pooled, 25% cut on each side), its stratified-bootstrap 95% CI."""
    from rliable import library as rly

    x = np.asarray(scores, float).reshape(len(scores), -1)
    with bootstrap_seed():
        point, ci = rly.get_interval_estimates({"x": x}, interquartile_mean, reps=BOOTSTRAP_REPS)
    return float(point["x"][0]), tuple(float(v) for v in np.ravel(ci["x"]))


def probability_of_improvement(x, y):
    """rliable's metrics.probability_of_improvement in numpy (it calls scipy once per env and resample): per
    env, P(X > Y) + P(X = Y) / 2 over all pairs of runs (Mann-Whitney's U / (n m)), averaged over envs."""
    x, y = x[:, None, :], y[None, :, :]
    return float(np.mean(np.sum((x > y) + 0.5 * (x == y), axis=(0, 1)) / (x.shape[0] * y.shape[1])))


def improvement(x, y, with_ci=True):
    """P(X > Y) of two runs x envs arrays (Mann-Whitney per env, averaged over envs), its 95% CI or None."""
    from rliable import library as rly

    x, y = (np.asarray(a, float).reshape(len(a), -1) for a in (x, y))
    if not with_ci:
        return probability_of_improvement(x, y), None
    with bootstrap_seed():
        point, ci = rly.get_interval_estimates({"p": (x, y)}, probability_of_improvement, reps=BOOTSTRAP_REPS)
    return float(point["p"]), tuple(float(v) for v in np.ravel(ci["p"]))
