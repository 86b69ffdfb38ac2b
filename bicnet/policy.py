"""A policy: an actor network alone, acting greedily on numpy observations.

What actors and evaluators run (they load published weights into it and never train), and what
``Learner.act`` runs for its actor and for the policy it delivers: one code path for acting.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class Policy:
    """``act(obs (B, N, D), alive (B, N)) -> actions (B, N, A)``, numpy in and out, of ``network``."""

    def __init__(self, network: nn.Module, device: str | torch.device = "cpu"):
        self.network = network
        self.device = torch.device(device)

    @property
    def periodic(self):
        """The network's circular action entries (``networks`` module docstring), or None."""
        return self.network.periodic

    @torch.inference_mode()  # cheaper than no_grad: no version counters or views tracked
    def act(self, obs: np.ndarray, alive: np.ndarray) -> np.ndarray:
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        m = torch.as_tensor(alive, dtype=torch.bool, device=self.device)
        return self.network(o, m).cpu().numpy()
