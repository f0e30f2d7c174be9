"""Symbolic nonlinear plants (CasADi) with a ZOH discrete step and exact linearisation."""

from .base import Plant
from .cartpole import CartPole
from .double_cartpole import DoubleCartPole

__all__ = ["Plant", "CartPole", "DoubleCartPole"]
