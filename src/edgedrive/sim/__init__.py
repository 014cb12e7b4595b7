"""The driving simulator: highway-env's racetrack with the thesis's observation, route, reward and
terminations (the env is :class:`edgedrive.sim.env.DriveEnv`)."""
