"""gptrack_ctrl: reference tracking with preview, classical LQ beside the GP self-tuning regulator.

Classical: :func:`design_lq_tracker` (augmented-state LQ tracking on a CasADi linearisation) and
:func:`design_nmpc_tracker` (nonlinear MPC with preview on the symbolic plant, IPOPT).
Learned: :class:`SelfTuningRegulator` (Hall, Rasmussen & Maciejowski 2011). Both give controllers with the
same call ``ctrl(x, preview) -> u`` that :func:`simulate` and :func:`evaluate` run on the true plant.
"""

from ._io import load
from .costs import QuadraticCost, SaturatingCost, tracking_cost
from .dynamics import DynamicsModel
from .estimate import KalmanObserver, OutputFeedback, UnscentedObserver
from .governor import ReferenceGovernor
from .gp import GPModel
from .lq import LQTracker, UnstableDesignWarning, design_lq_tracker, tune_lq_tracker
from .nmpc import NMPCSolverWarning, NMPCTracker, design_nmpc_tracker
from .optimize import optimize_policy
from .plants import CartPole, DoubleCartPole, Plant
from .policies import (
    LinearPolicy,
    NestedQuadraticPolicy,
    NestedSaturatedPolicy,
    QuadraticPolicy,
    SaturatedLinearPolicy,
    SaturatedQuadraticPolicy,
)
from .propagate import long_term_cost, predict_trajectory
from .reference import LinearReference, cart_position_map
from .regulator import LearnedTracker, SelfTuningRegulator
from .simulate import TipCost, Trajectory, ZeroController, evaluate, simulate

__version__ = "0.1.0"

__all__ = [
    "CartPole", "DoubleCartPole", "DynamicsModel", "GPModel", "KalmanObserver", "LQTracker", "LearnedTracker",
    "LinearPolicy", "LinearReference", "NMPCSolverWarning", "NMPCTracker", "NestedQuadraticPolicy",
    "NestedSaturatedPolicy", "OutputFeedback", "Plant", "QuadraticCost", "QuadraticPolicy", "ReferenceGovernor",
    "SaturatedLinearPolicy", "SaturatedQuadraticPolicy", "SaturatingCost", "SelfTuningRegulator", "TipCost",
    "Trajectory", "UnscentedObserver", "UnstableDesignWarning", "ZeroController", "cart_position_map",
    "design_lq_tracker", "design_nmpc_tracker", "evaluate", "load", "long_term_cost", "optimize_policy",
    "predict_trajectory", "simulate", "tracking_cost", "tune_lq_tracker",
]
