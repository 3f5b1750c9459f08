"""Baselines: the reference predictors (stay still, constant velocity, + gravity)."""

from .reference import REFERENCE_PREDICTORS, constant_velocity, constant_velocity_gravity, stay_still

__all__ = ["REFERENCE_PREDICTORS", "constant_velocity", "constant_velocity_gravity", "stay_still"]
