"""Linear MPC: the Jacobian is evaluated once, at the linearisation point."""

from __future__ import annotations

import numpy as np
from mpclab.core.controllers.base import LinearModelMPC


class LinearMPC(LinearModelMPC):
    """y(k+1) = y(k) + T J(q_lin) u(k), q_lin fixed (config.linearization_q, else the
    joints at reset: the start pose). The measured pose is the model's state. The QP's
    Hessian and constraint matrix never change: only its gradient and bounds do."""

    name = "lmpc"
    description = "Linear MPC: model linearised once, at the start pose"
    structure_changes = False

    def reset(self, q0, u0=None) -> None:
        super().reset(q0, u0)
        q_lin = self.config.linearization_q
        self.q_lin = np.array(q0 if q_lin is None else q_lin, float)
        self.B = self.jacobian(self.q_lin)
        self._lin[:] = self.B.ravel(order="F")  # CasADi reads (6, 6) column-major

    def _set_linearisation(self) -> None:
        if not hasattr(self, "B"):
            self.reset(self._q)

    def _reference_jacobian(self, q):
        return self.B
