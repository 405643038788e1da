"""GMR + LQT and HMM + LQT: a probabilistic reference tracked by a linear quadratic tracker."""

from __future__ import annotations

import numpy as np

from ..policies import LinearGaussianController, phase_of_steps
from .gmm import GaussianMixture
from .hmm import LeftRightHMM
from .lqt import linear_quadratic_tracker

#: LQT control cost R = CONTROL_COST · I relative to reference precisions of order 1/var.
CONTROL_COST = 1e-3


def _tracker(reference_mean, reference_cov, dynamics, control_cost, name):
    precision = np.linalg.inv(reference_cov)  # small (n × n) blocks, well conditioned by reg
    K, k = linear_quadratic_tracker(dynamics.A, dynamics.B, reference_mean, precision, control_cost)
    return LinearGaussianController(K, k, name=name)


def fit_gmr_lqt(demos, dynamics, n_components: int = 10, reg: float = 1e-5,
                control_cost: float = CONTROL_COST, seed: int = 0):
    """GMM over [t, x, ẋ] by EM; GMR of [x, ẋ] given t at each step; LQT tracking the GMR means
    with their precisions as weights. Returns (controller, gmm)."""
    T = demos.n_steps
    t = np.tile(phase_of_steps(T), demos.n_demos)[:, None]
    data = np.concatenate([t, demos.state.reshape(-1, demos.state_dim)], axis=1)
    gmm = GaussianMixture.fit(data, n_components, reg=reg * np.r_[1.0, data[:, 1:].var(0)], seed=seed)
    mean, cov = gmm.condition([0], phase_of_steps(T)[:, None])
    return _tracker(mean, cov, dynamics, control_cost, "gmr_lqt"), gmm


def fit_hmm_lqt(demos, dynamics, n_states: int = 10, reg: float = 1e-5,
                control_cost: float = CONTROL_COST):
    """Left-right HMM over [x, ẋ]; its most likely state sequence over the horizon gives a
    piecewise-constant reference (state means and precisions) for the LQT. Returns
    (controller, hmm)."""
    hmm = LeftRightHMM.fit(demos.state, n_states, reg=reg * demos.state.reshape(-1, demos.state_dim).var(0))
    states = hmm.state_sequence(demos.n_steps)
    return _tracker(hmm.means[states], hmm.covs[states], dynamics, control_cost, "hmm_lqt"), hmm
