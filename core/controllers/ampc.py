"""Adaptive MPC: the Jacobian is re-evaluated from the measured joints every sample."""

from __future__ import annotations

from mpclab.core.controllers.base import LinearModelMPC


class AdaptiveMPC(LinearModelMPC):
    """y(k+1) = y(k) + T J(q(k)) u(k), J re-evaluated at every sample from the measured
    joints (inside the compiled QP builder). The QP keeps its shape (fixed sparsity): only
    its numbers change, and the DAQP workspace is updated in place."""

    name = "ampc"
    description = "Adaptive MPC: model re-linearised at the measured joints every sample"

    def _reference_jacobian(self, q):
        return self.jacobian(q)
