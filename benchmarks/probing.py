"""Linear probes: ridge regression from a representation to a target, scored by held-out R^2.

One place for the probes of the benchmarks (``agg_probe.py``: a^agg -> the action;
``transfer.py``: z_t and a^agg -> the simulator's state). Features are standardised on the
fitting rows; the intercept is not penalised. :func:`choose_alpha` picks the ridge strength by
cross-validation over groups of the fitting rows (episodes, so that temporally correlated
neighbours never sit on both sides of a fold), so the held-out rows never choose anything.
"""

from __future__ import annotations

import numpy as np

ALPHAS: tuple[float, ...] = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)
# A target column is scored only where it varies: by more than MIN_STD on the fitting rows (a
# body part at rest, an absent object) and, on the held-out rows, by at least HELD_OUT_SHARE of
# its fitting variance (else R^2 divides by almost nothing: a part that moved in the fitting
# episodes but barely in the held-out ones).
MIN_STD = 1e-6
HELD_OUT_SHARE = 0.01


def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, scale, weights) of a ridge regression of ``y`` [N, D] on ``x`` [N, F]; the last
    row of ``weights`` [F + 1, D] is the unpenalised intercept."""
    if alpha < 0:
        raise ValueError(f"alpha must be >= 0, got {alpha}")
    mu, sd = x.mean(0), x.std(0) + 1e-8
    a = np.concatenate([(x - mu) / sd, np.ones((len(x), 1))], 1)
    reg = alpha * np.eye(a.shape[1])
    reg[-1, -1] = 0.0
    return mu, sd, np.linalg.solve(a.T @ a + reg, a.T @ y)


def ridge_predict(fit: tuple[np.ndarray, np.ndarray, np.ndarray], x: np.ndarray) -> np.ndarray:
    """Predictions [N, D] of a :func:`ridge_fit` for ``x`` [N, F]."""
    mu, sd, w = fit
    return np.concatenate([(x - mu) / sd, np.ones((len(x), 1))], 1) @ w


def r2_per_column(y: np.ndarray, pred: np.ndarray, fit_var: np.ndarray | None = None
                  ) -> np.ndarray:
    """R^2 of each column of ``pred`` against ``y`` [N, D]; NaN where the column is not scored
    (``fit_var``: its variance on the fitting rows; see MIN_STD and HELD_OUT_SHARE)."""
    var = y.var(0)
    ss_res = ((y - pred) ** 2).sum(0)
    out = 1.0 - ss_res / np.maximum(var * len(y), 1e-300)
    unscored = var < MIN_STD**2
    if fit_var is not None:
        unscored |= (fit_var < MIN_STD**2) | (var < HELD_OUT_SHARE * fit_var)
    out[unscored] = np.nan
    return out


def ridge_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
             alpha: float) -> float:
    """Held-out R^2 of a ridge regression, averaged over the target's scored columns."""
    return float(np.nanmean(r2_per_column(y_test, ridge_predict(
        ridge_fit(x_train, y_train, alpha), x_test))))


def choose_alpha(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 4,
                 alphas: tuple[float, ...] = ALPHAS) -> float:
    """The ridge strength of ``alphas`` with the best mean R^2 in ``folds``-fold cross-validation
    over the distinct ``groups`` [N] of the fitting rows (whole groups per fold)."""
    ids = np.unique(groups)
    if len(ids) < 2:
        raise ValueError("choose_alpha needs rows from at least two groups (episodes)")
    parts = np.array_split(ids, min(folds, len(ids)))
    scores = []
    for alpha in alphas:
        fold_scores = []
        for part in parts:
            held = np.isin(groups, part)
            pred = ridge_predict(ridge_fit(x[~held], y[~held], alpha), x[held])
            r2 = r2_per_column(y[held], pred, y[~held].var(0))
            if np.isfinite(r2).any():
                fold_scores.append(np.nanmean(r2))
        scores.append(np.mean(fold_scores) if fold_scores else -np.inf)
    return float(alphas[int(np.argmax(scores))])


def probe(x_fit: np.ndarray, y_fit: np.ndarray, groups: np.ndarray, x_test: np.ndarray,
          y_test: np.ndarray) -> tuple[np.ndarray, float]:
    """Held-out R^2 per target column of a ridge probe whose strength is chosen on the fitting
    rows alone (:func:`choose_alpha`), and that strength."""
    alpha = choose_alpha(x_fit, y_fit, groups)
    pred = ridge_predict(ridge_fit(x_fit, y_fit, alpha), x_test)
    return r2_per_column(y_test, pred, y_fit.var(0)), alpha
