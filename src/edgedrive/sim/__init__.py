"""The driving simulator: highway-env's racetrack with the thesis's observation, route, reward and
terminations."""

from edgedrive.sim.env import DriveEnv, make_env

__all__ = ["DriveEnv", "make_env"]
