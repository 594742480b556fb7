"""The client package: the device-side library and simulators.

:mod:`client.systems` holds pure, seeded simulators of the WyNDA benchmark systems (numpy in,
numpy out), for tests, demos and synthetic device fleets.
"""

from client.systems import SYSTEMS, BenchmarkSystem, Trajectory, drifting_msd, get_system, msd

__all__ = ["SYSTEMS", "BenchmarkSystem", "Trajectory", "drifting_msd", "get_system", "msd"]
