"""The papers' constants in one place: seeds of the fixed state sets, the 2017 cases, and the published figures.

Kumar, Ha & Liu, "Learning a Unified Control Policy for Safe Falling" (IROS 2017), and Ha & Liu,
"Multiple Contact Planning for Minimizing Damage of Humanoid Falls" (IROS 2015). ``docs/paper.md``
summarises what they report.
"""

from __future__ import annotations

EVAL_SEED = 2017
"""Seed of the fixed evaluation states of the training curve. Training and its DP experience use the run's seed."""
TEST_SEED = 2018
"""Seed of the held-out states of the final policy-against-DP comparison (train.py's summary and eval.py's default)."""

CASES = (("two_feet", 3.0), ("unbalanced", 5.0), ("one_foot", 6.0))
"""The 2017 paper's three hardware cases: (stance, push on the back of the torso in N, for 0.1 s)."""

SWEEP_PUSHES = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)
"""The full-body sweep's pushes for the BioloidGP (N, 0.1 s on the back of the torso): the span of the 2017 cases,
from no fall to a hard one; other robots scale them by their ``push_scale``."""

TABLE_I = {("two_feet", 3.0): (0.90, 0.58, 0.53), ("unbalanced", 5.0): (2.50, 0.53, 0.45), ("one_foot", 6.0): (2.10, 0.45, 0.43)}
"""The 2017 paper's Table I: max impulse (N s) of Unplanned, DP and the policy in each case. Its hardware head
accelerations (Unplanned against policy: 5.7 / 2.9 G at 3 N from two feet, 6.4 / 2.3 G at 5 N from one foot)
came from the real robot; the simulated peaks here are the counterpart, not a reproduction."""

ABSTRACT_RESULTS = {"policy_mean_reward": 0.8093, "dp_mean_reward": 0.7784, "policy_win_rate": 0.641,
                    "policy_mean_max_impulse": 0.2540, "dp_mean_max_impulse": 0.2997}
"""The 2017 paper's comparison on 1000 test states of the abstract model (policy against its DP)."""

QUERY_S = {"policy": 0.0008, "ik": 0.025}
"""The 2017 paper's query times: the network 0.8 ms, the IK 25 ms (the DP took 1-10 s per plan)."""
