"""A batched highway: highway-env's ``highway`` scenario as array operations over K envs.

highway-env steps every car as a Python object (the ``highway`` world runs at 14-22 steps/s
here). This engine keeps the same scenario (the project's ``highway`` world: highway-fast-v0's
straight 3-lane road, 20 IDM/MOBIL cars, 30 s, 5 Hz simulation, the danger set of
envs/highway.py) and steps K copies at once with numpy. It is checked against highway-env itself
(tests/test_batched_highway.py); docs/batched_highway.md says how closely, and how fast.

- :mod:`~envs.batched_highway.scenario`: the constants (read from highway-env's classes) and
  the settings a user may change;
- :mod:`~envs.batched_highway.traffic`: the state arrays and the spawn;
- :mod:`~envs.batched_highway.dynamics`: one simulation step (controllers, IDM, MOBIL,
  bicycle, collisions);
- :mod:`~envs.batched_highway.observation`, :mod:`~envs.batched_highway.reward`: the read-outs;
- :mod:`~envs.batched_highway.engine`: one decision of K envs;
- :mod:`~envs.batched_highway.envs`: the gymnasium ``VectorEnv`` and single env;
- :mod:`~envs.batched_highway.transfer`: state transfer to and from highway-env.
"""

from envs.batched_highway.engine import HighwayBatch
from envs.batched_highway.envs import BatchedHighwayEnv, BatchedHighwayVectorEnv
from envs.batched_highway.scenario import Scenario

__all__ = ["BatchedHighwayEnv", "BatchedHighwayVectorEnv", "HighwayBatch", "Scenario"]
