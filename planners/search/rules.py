"""The selection and backup rules of IS-DESPOT* as pure functions (paper Sec. III-B, III-C).

DESPOT (Somani et al. 2013; Ye et al. 2017) descends by weighted excess uncertainty
(:func:`weu`); R-DESPOT blocks nodes that cannot beat their default value
(:func:`is_blocked`); IS-DESPOT (Luo et al. 2018) reweights scenarios by p/q
(:func:`propagate_weights`); HyPlan's deployment blends the lower bound with the upper one
by the learner's confidence (:func:`vertical_pruning_lower`), which closes nodes
(:func:`closed_by_confidence`); the planner policy pi is a
tempered softmax of the root's Q lower bounds (:func:`planner_policy`), its temperature
following the scenario-sampling error of the Q values (:func:`deficit_standard_errors`,
:func:`sampling_error_temperature`).

Value scale: the values passed here are *local* (a node's weighted mean discounted return
from its own depth on, as a bound callback returns it); where DESPOT's rules are written for
*global* values (times w(b)/w(root) and gamma**depth) the conversion is applied here.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CLIP_TOLERANCE",
    "closed_by_confidence",
    "deficit_standard_errors",
    "entropy",
    "is_blocked",
    "planner_policy",
    "propagate_weights",
    "real_violation",
    "sampling_error_temperature",
    "vertical_pruning_lower",
    "weu",
]

# U < L by less than this (relative) is floating-point noise of the backup, not a bound error.
CLIP_TOLERANCE = 1e-9


def weu(
    gap: np.ndarray,
    weight: np.ndarray,
    depth: np.ndarray,
    root_gap: float,
    root_weight: float,
    xi: float,
    discount: float,
) -> np.ndarray:
    """Weighted excess uncertainty of belief nodes (DESPOT, Ye et al. 2017, Sec. 5.2).

    DESPOT defines WEU(b) = eps(b) - xi * w(b)/w(root) * eps(root), with eps the gap of
    *global* bounds (multiplied by w(b)/w(root) and gamma**depth). In the local values of
    this module that is ``w/w_root * (gamma**depth * gap - xi * root_gap)``.

    Args:
        gap: ``[m]`` local bound gaps U(b) - L(b).
        weight: ``[m]`` scenario weights w(b).
        depth: ``[m]`` depths of the nodes.
        root_gap: U(root) - L(root).
        root_weight: w(root).
        xi: WEU rate.
        discount: gamma.

    Returns:
        ``[m]`` WEU values in global value units; a trial continues only into a positive one.
    """
    frac = np.asarray(weight, dtype=np.float64) / root_weight
    scaled_gap = np.power(discount, np.asarray(depth, dtype=np.float64)) * gap
    return frac * (scaled_gap - xi * root_gap)


def is_blocked(
    util_upper: np.ndarray,
    default_lower: np.ndarray,
    penalty: np.ndarray,
    count: int | np.ndarray = 1,
) -> np.ndarray:
    """R-DESPOT blocking test: True where expanding further cannot beat the default value.

    A policy subtree that improves on the default policy at b contains at least ``count``
    policy nodes, each costing lambda (the node's local ``penalty`` = lambda / (w(b)/w(root)
    * gamma**depth)). If even the unregularised upper bound minus that cost does not exceed
    the default (lower) value, b is blocked: its value is its default value.

    Args:
        util_upper: ``[m]`` unregularised local upper bounds.
        default_lower: ``[m]`` default (initial lower bound) values.
        penalty: ``[m]`` local lambda penalties per policy node.
        count: policy nodes an improvement needs (>= 1).
    """
    return np.asarray(util_upper) - np.asarray(count) * np.asarray(penalty) <= np.asarray(
        default_lower
    )


def propagate_weights(
    weights: np.ndarray, importance: np.ndarray, normalize: bool = True
) -> np.ndarray:
    """IS-DESPOT weight update of one expansion.

    Every scenario's weight is multiplied by its transition's p/q factor; with
    ``normalize`` the weights of each action are rescaled to sum to the parent's weight
    (self-normalised importance sampling: the children of one (node, action) together
    weigh as much as the node). An action whose factors are all 0 keeps weight 0.

    Args:
        weights: ``[n]`` scenario weights at the parent (sum = w(parent)).
        importance: ``[A, n]`` p/q factors of each scenario under each action.
        normalize: renormalise per action.

    Returns:
        ``[A, n]`` weights after the transition.
    """
    raw = weights[None, :] * importance
    if not normalize:
        return raw
    sums = raw.sum(axis=1, keepdims=True)
    scale = np.divide(weights.sum(), sums, out=np.zeros_like(sums), where=sums > 0)
    return raw * scale


def planner_policy(
    q_lower: np.ndarray, temperature: float | np.ndarray, floor: float = 1e-6
) -> np.ndarray:
    """Planner policy pi over the A actions: a tempered softmax of Q_L, floored.

    pi(a) is proportional to exp((Q_L(a) - max_b Q_L(b)) / T_a): each action's deficit to
    the best one, in units of its temperature (one temperature for all: the plain
    softmax(Q_L / T)). The floor keeps every entry strictly positive, since pi is the
    denominator of the planner-ratio PPO loss (paper Sec. III-B).

    Args:
        q_lower: ``[A]`` root Q lower bounds (finite).
        temperature: T > 0, a scalar or ``[A]`` per action (value units).
        floor: probability mass added to every action before renormalising.

    Returns:
        ``[A]`` probabilities summing to 1, each > 0 (for floor > 0); uniform where the
        Q values are equal.
    """
    q = np.asarray(q_lower, dtype=np.float64)
    logits = (q - q.max()) / np.asarray(temperature, dtype=np.float64)
    p = np.exp(logits)
    p /= p.sum()
    p = (p + floor) / (1.0 + floor * p.shape[0])
    return p


def deficit_standard_errors(values: np.ndarray, weights: np.ndarray, best: int) -> np.ndarray:
    """Scenario-sampling standard errors of the Q deficits ``Q(a) - Q(best)``.

    Q(a) is the self-normalised weighted mean of the scenarios' returns v[a, s]; the
    scenarios are shared by all actions (common random numbers), so a deficit's error is
    that of the paired differences. Its linearised (delta-method) variance is
    ``sum_s psi_s**2`` with ``psi_s = wn[a, s] (v[a, s] - Q(a)) - wn[best, s] (v[best, s]
    - Q(best))``, ``wn`` the weights normalised per action; with K equal weights that is
    the variance of the paired differences over K.

    Args:
        values: ``[A, K]`` returns of each scenario under each action.
        weights: ``[A, K]`` their non-negative weights (an action of weight 0 gets SE 0).
        best: the action the deficits are taken to.

    Returns:
        ``[A]`` standard errors (0 at ``best``).
    """
    v = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    sums = w.sum(axis=1, keepdims=True)
    wn = np.divide(w, sums, out=np.zeros_like(w), where=sums > 0)
    q = (wn * v).sum(axis=1, keepdims=True)
    psi = wn * (v - q)
    diff = psi - psi[best]
    return np.sqrt((diff * diff).sum(axis=1))


def sampling_error_temperature(
    std_errors: np.ndarray, scale: float, min_temperature: float
) -> np.ndarray:
    """The temperatures ``max(min_temperature, scale * SE)`` of the sampling-error rule.

    With them, an action whose Q lower bound is z standard errors below the best one has
    odds exp(-z / scale) against the best: pi concentrates on the argmax when the Q values
    differ by more than their sampling error and spreads where they do not. The minimum
    makes Q differences far below it (rounding, deterministic ties) count as ties.

    Args:
        std_errors: ``[A]`` standard errors of the deficits (:func:`deficit_standard_errors`).
        scale: c > 0.
        min_temperature: > 0, value units.
    """
    return np.maximum(min_temperature, scale * np.asarray(std_errors, dtype=np.float64))


def entropy(pi: np.ndarray) -> float:
    """``-sum pi log pi`` [nats] of a distribution (0 log 0 = 0)."""
    p = np.asarray(pi, dtype=np.float64)
    nz = p[p > 0]
    return float(-(nz * np.log(nz)).sum())


def vertical_pruning_lower(
    lower_tr: np.ndarray, upper: np.ndarray, confidence: np.ndarray
) -> np.ndarray:
    """Confidence-blended lower bound of HyPlan's deployment (paper Sec. III-C).

    L(b) = (1 - phi_b) L_tr(b) + phi_b U(b), phi clipped to [0, 1]: a confident learner
    shrinks the bound gap, so trials end early at familiar nodes. The search applies it
    to the new nodes whose upper bound came with a confidence
    (:class:`planners.model.UpperBound`).

    Args:
        lower_tr: ``[m]`` training lower bounds L_tr (the lower callback's values).
        upper: ``[m]`` upper bounds U (calibrated NavPPO mean).
        confidence: ``[m]`` confidences phi.
    """
    phi = np.clip(confidence, 0.0, 1.0)
    return (1.0 - phi) * lower_tr + phi * upper


def closed_by_confidence(
    gap: np.ndarray,
    unblended_gap: np.ndarray,
    confidence: np.ndarray,
    weight: np.ndarray,
    depth: np.ndarray,
    root_gap: float,
    root_weight: float,
    xi: float,
    discount: float,
) -> np.ndarray:
    """True where the confidence blend closed a node: with its blended gap a trial that
    reaches it stops there (:func:`weu` <= 0), with the gap of the unblended lower bound
    it would not (WEU > 0), and phi > 0.

    Args:
        gap: ``[m]`` local gaps U - L, L the blended lower bound.
        unblended_gap: ``[m]`` local gaps U - L_tr, L_tr the lower callback's value (NaN
            where that was not finite: never closed).
        confidence: ``[m]`` phi of the blend (0 without one).
        weight, depth, root_gap, root_weight, xi, discount: as :func:`weu` takes them.
    """
    args = (weight, depth, root_gap, root_weight, xi, discount)
    with np.errstate(invalid="ignore"):
        closed = (weu(gap, *args) <= 0.0) & (weu(unblended_gap, *args) > 0.0)
    return closed & (np.asarray(confidence) > 0.0)


def real_violation(lower: np.ndarray | float, upper: np.ndarray | float) -> np.ndarray:
    """True where U < L by more than floating-point noise (a bound error worth counting).

    Args:
        lower, upper: local bounds (scalars or ``[m]``).
    """
    scale = np.maximum(1.0, np.abs(lower))
    return np.asarray(lower - upper > CLIP_TOLERANCE * scale)
