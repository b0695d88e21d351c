"""The smallest agent the suite runs: a class with ``fit`` and ``act`` and nothing else.

    offirl-bench eval --agent examples/smallest_agent.py:MeanExpertAction --task hopper-mixed

Without a ``Config`` it has nothing to ``--set``, and without ``save``/``load`` the run keeps no weights; the run
record and its score are complete all the same.
"""

import numpy as np


class MeanExpertAction:
    """Plays the expert's mean action in every state."""

    def fit(self, data, *, logger):
        """Average the expert demonstrations' actions."""
        self.action = data.expert.action.mean(axis=0)

    def act(self, obs):
        """The same action for every observation of the batch."""
        return np.repeat(self.action[None], len(obs), axis=0)
