"""`datafarm evaluate`: score a policy on the target tasks in simulation through DROID's interface.

`env` (the DROID-interface rollout), `policies` (served, replayed, LeRobot), `wire` (openpi's
websocket protocol), `run` (trials, resume, summary), `serve` (`datafarm serve`).
"""
