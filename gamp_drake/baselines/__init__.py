"""Baselines the paper compares with: ProMP (with conditioning), GMR + LQT, HMM + LQT, behaviour
cloning. Each fits on Demonstrations and yields a controller for the shared rollout code."""

from .gmm import GaussianMixture
from .hmm import LeftRightHMM, forward_backward
from .lqt import linear_quadratic_tracker
from .promp import ContextualProMP, ProMP, promp_tracker
from .trackers import fit_gmr_lqt, fit_hmm_lqt

__all__ = ["GaussianMixture", "LeftRightHMM", "forward_backward",
           "linear_quadratic_tracker", "ContextualProMP", "ProMP", "promp_tracker", "fit_gmr_lqt", "fit_hmm_lqt"]
