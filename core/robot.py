"""The IRB120 model: forward kinematics, Jacobians and limits, loaded from the URDF.

Conventions (used everywhere in MPC Lab):

* Units are SI: m, rad, rad/s, N m.
* A *pose* is the 6-vector ``(x, y, z, roll, pitch, yaw)`` of ``tool0`` in ``base_link``:
  position in m, orientation as URDF roll/pitch/yaw in rad, i.e. the rotation
  ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (fixed axes x, then y, then z).
* Angles are wrapped into ``(-pi, pi]`` (see :func:`wrap_angle`).

The model (:class:`RobotModel`) is immutable and may be shared; each user of it owns a
:class:`Robot` workspace (Pinocchio ``Data``), which is not thread safe.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

URDF_NAME = "irb120.urdf"


def urdf_path() -> Path:
    """The project's URDF of the IRB120 (package data of ``mpclab.urdf``)."""
    return Path(str(resources.files("mpclab.urdf") / URDF_NAME))


TOOL_FRAME = "tool0"
N_JOINTS = 6
CHANNELS = ("x", "y", "z", "roll", "pitch", "yaw")
POSITION_CHANNELS = slice(0, 3)
ANGLE_CHANNELS = slice(3, 6)


def wrap_angle(angle):
    """Wrap an angle [rad] (scalar or array) into ``(-pi, pi]``; ``pi`` stays ``pi``."""
    a = np.asarray(angle, dtype=float)
    wrapped = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return wrapped if wrapped.ndim else float(wrapped)


def pose_error(target, pose):
    """``target - pose`` for poses (..., 6), the angle channels wrapped into (-pi, pi]."""
    err = np.asarray(target, dtype=float) - np.asarray(pose, dtype=float)
    err = np.array(err, copy=True)
    err[..., ANGLE_CHANNELS] = wrap_angle(err[..., ANGLE_CHANNELS])
    return err


def rpy_matrix(rpy) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (3, 3) of URDF roll, pitch, yaw [rad]."""
    return pin.rpy.rpyToMatrix(*np.asarray(rpy, dtype=float))


def rotation_error(target_rpy, R) -> np.ndarray:
    """The rotation vector (3,) [rad] log(R_target R^T) in the base frame: the rotation still
    to go from R to the target, free of the rpy singularity."""
    return np.asarray(pin.log3(rpy_matrix(target_rpy) @ np.asarray(R, float).T))


@dataclass(frozen=True)
class JointLimits:
    """Joint limits read from the URDF, shape (6,) each."""

    lower: np.ndarray  # rad
    upper: np.ndarray  # rad
    velocity: np.ndarray  # rad/s
    effort: np.ndarray  # N m


class RobotModel:
    """Immutable Pinocchio model of the arm, from the URDF."""

    def __init__(self, urdf: Path | str | None = None, tool_frame: str = TOOL_FRAME):
        self.urdf_path = Path(urdf) if urdf is not None else urdf_path()
        self.model = pin.buildModelFromUrdf(str(self.urdf_path))
        if self.model.nq != N_JOINTS:
            raise ValueError(f"expected a {N_JOINTS}-joint arm, the URDF has {self.model.nq}")
        if not self.model.existFrame(tool_frame):
            raise ValueError(f"frame {tool_frame!r} is not in {self.urdf_path.name}")
        self.tool_frame = tool_frame
        self.tool_frame_id = self.model.getFrameId(tool_frame)
        self.joint_names = tuple(self.model.names[1:])
        self.limits = JointLimits(
            lower=np.array(self.model.lowerPositionLimit, dtype=float),
            upper=np.array(self.model.upperPositionLimit, dtype=float),
            velocity=np.array(self.model.velocityLimit, dtype=float),
            effort=np.array(self.model.effortLimit, dtype=float),
        )
        for arr in (self.limits.lower, self.limits.upper, self.limits.velocity, self.limits.effort):
            arr.setflags(write=False)

    @cached_property
    def digest(self) -> str:
        """A stable name of this model (its URDF's bytes and tool frame): what compiled
        functions of the model are keyed by, across processes."""
        import hashlib

        h = hashlib.sha256(self.urdf_path.read_bytes() + self.tool_frame.encode())
        return h.hexdigest()[:16]

    @cached_property
    def chain(self) -> list[tuple[np.ndarray, np.ndarray, str]]:
        """The kinematic chain as read by Pinocchio: per joint (rotation (3,3), translation
        (3,) of the joint frame in its parent, axis letter 'x'|'y'|'z'), then the tool frame
        placement with axis ``''``. Used to build independent models (CasADi) of the same
        chain without retyping it."""
        out = []
        for j in range(1, self.model.njoints):
            placement = self.model.jointPlacements[j]
            kind = self.model.joints[j].shortname()
            if kind not in ("JointModelRX", "JointModelRY", "JointModelRZ"):
                raise ValueError(f"joint {self.model.names[j]}: unsupported type {kind}")
            out.append((placement.rotation.copy(), placement.translation.copy(), kind[-1].lower()))
        frame = self.model.frames[self.tool_frame_id]
        out.append((frame.placement.rotation.copy(), frame.placement.translation.copy(), ""))
        return out


class Robot:
    """A workspace over a :class:`RobotModel`: kinematics at given joint angles."""

    def __init__(self, model: RobotModel | None = None):
        self.model = model if model is not None else default_model()
        self._pin = self.model.model
        self._data = self._pin.createData()
        self.limits = self.model.limits

    # -- kinematics -----------------------------------------------------------------
    def tool_transform(self, q) -> pin.SE3:
        """T_base_tool at joints q (6,) [rad]."""
        q = np.asarray(q, dtype=float)
        pin.framesForwardKinematics(self._pin, self._data, q)
        return self._data.oMf[self.model.tool_frame_id]

    def pose(self, q) -> np.ndarray:
        """tool0 pose (6,): x, y, z [m], roll, pitch, yaw [rad] (URDF rpy, wrapped)."""
        T = self.tool_transform(q)
        out = np.empty(6)
        out[:3] = T.translation
        out[3:] = pin.rpy.matrixToRpy(T.rotation)
        # matrixToRpy's angles come from atan2, in [-pi, pi]: only -pi is outside (-pi, pi]
        # (the wrap is half of this function's time, and it runs every step, often twice)
        if not (out[3] > -math.pi and out[4] > -math.pi and out[5] > -math.pi):
            out[3:] = wrap_angle(out[3:])
        return out

    def geometric_jacobian(self, q) -> np.ndarray:
        """(6, 6) geometric Jacobian of tool0: rows (v [m/s], omega [rad/s]) in the base
        frame at the tool origin (Pinocchio LOCAL_WORLD_ALIGNED)."""
        q = np.asarray(q, dtype=float)
        pin.computeJointJacobians(self._pin, self._data, q)
        pin.updateFramePlacements(self._pin, self._data)
        return pin.getFrameJacobian(
            self._pin, self._data, self.model.tool_frame_id, pin.LOCAL_WORLD_ALIGNED
        ).copy()

    def analytic_jacobian(self, q, damping: float = 1e-3) -> np.ndarray:
        """(6, 6) Jacobian of the pose representation the MPC predicts:
        d(x, y, z, roll, pitch, yaw)/dq = blockdiag(I, E(rpy)^-1) @ J_geometric, with E(rpy)
        the rpy-rate matrix ``omega = E @ d(rpy)/dt`` (omega in the base frame:
        ``pin.rpy.computeRpyJacobian`` in LOCAL_WORLD_ALIGNED; ``det(E) = cos(pitch)``).

        Near the rpy singularity (pitch = +-pi/2) E^-1 is replaced by the damped
        pseudo-inverse (E^T E + lambda^2 I)^-1 E^T with ``lambda = damping`` scaled in only
        where cos(pitch) is small, so the model stays finite.
        """
        J = self.geometric_jacobian(q)
        rpy = self.pose(q)[3:]
        cp = abs(np.cos(rpy[1]))
        if cp > 1e-2:
            E_inv = pin.rpy.computeRpyJacobianInverse(rpy, pin.LOCAL_WORLD_ALIGNED)
        else:
            E = pin.rpy.computeRpyJacobian(rpy, pin.LOCAL_WORLD_ALIGNED)
            lam2 = damping**2 * (1.0 - cp / 1e-2) + 1e-12
            E_inv = np.linalg.solve(E.T @ E + lam2 * np.eye(3), E.T)
        out = J.copy()
        out[3:] = E_inv @ J[3:]
        return out

    def jacobian_condition(self, q) -> float:
        """Condition number of the geometric Jacobian (inf at a singularity)."""
        s = np.linalg.svd(self.geometric_jacobian(q), compute_uv=False)
        return float(s[0] / s[-1]) if s[-1] > 1e-12 else float("inf")

    # -- dynamics helpers -------------------------------------------------------------
    def gravity(self, q) -> np.ndarray:
        """Generalised gravity torques (6,) [N m] at q."""
        return pin.computeGeneralizedGravity(self._pin, self._data, np.asarray(q, float)).copy()

    def mass_matrix(self, q) -> np.ndarray:
        M = pin.crba(self._pin, self._data, np.asarray(q, dtype=float))
        return np.triu(M) + np.triu(M, 1).T

    def forward_dynamics(self, q, qd, tau) -> np.ndarray:
        """Joint accelerations (6,) [rad/s^2] (Pinocchio ABA)."""
        return pin.aba(self._pin, self._data, q, qd, tau).copy()

    # -- limits ---------------------------------------------------------------------
    def within_limits(self, q, tol: float = 1e-9) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.limits.lower - tol) and np.all(q <= self.limits.upper + tol))

    def ik_residual(self, target_pose, q) -> np.ndarray:
        """(6,) what IK drives to zero: the position error p_target - p [m] and the rotation
        vector log(R_target R^T) [rad] (base frame), free of the rpy singularity."""
        target = np.asarray(target_pose, dtype=float)
        T = self.tool_transform(q)
        return np.concatenate([target[:3] - T.translation, rotation_error(target[3:], T.rotation)])

    def inverse_kinematics(
        self, target_pose, q_init, iterations: int = 200, tol: float = 1e-7
    ) -> tuple[np.ndarray, bool]:
        """IK to a pose (6,) within the joint ranges; returns (q, converged).

        Bounded nonlinear least squares (``scipy.optimize.least_squares``, trust-region
        reflective, ``bounds`` = the joint ranges) over :meth:`ik_residual` from ``q_init``
        (clipped into the ranges), at most ``iterations`` residual evaluations; converged
        when the residual's norm (m and rad mixed) is below ``tol``. Local: it finds the
        solution near ``q_init``. For scenario checks and tests, not used by the controllers.
        """
        target = np.asarray(target_pose, dtype=float)
        R_target = rpy_matrix(target[3:])
        lower, upper = self.limits.lower, self.limits.upper

        def jacobian(q):
            # d/dq log(R_target R(q)^T) = -Jlog3 @ J_omega (a right perturbation by -omega)
            R_rel = R_target @ self.tool_transform(q).rotation.T
            J = self.geometric_jacobian(q)
            return -np.vstack([J[:3], pin.Jlog3(R_rel) @ J[3:]])

        solution = least_squares(
            lambda q: self.ik_residual(target, q),
            np.clip(np.asarray(q_init, dtype=float), lower, upper),
            jac=jacobian,
            bounds=(lower, upper),
            method="trf",
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
            max_nfev=iterations,
        )
        q = np.clip(solution.x, lower, upper)
        return q, bool(np.linalg.norm(self.ik_residual(target, q)) < tol)

    # -- reach and singularity -------------------------------------------------------
    def reach(self, target_pose, q_seed, iterations: int = 100) -> dict:
        """Whether a pose (6,) can be reached within the joint ranges.

        A quick geometric test first: the wrist centre (0.072 m behind tool0 along its z
        axis) must lie within the shoulder-to-wrist reach (0.27 m + |(0.302, 0.07)| m =
        0.58 m from joint 2's axis, the arm's specified reach); then bounded IK
        (:meth:`inverse_kinematics`) from ``q_seed``. Returns ``reachable``,
        ``wrist_distance_m``, ``max_reach_m`` and ``residual`` (the norm of the IK's remaining
        :meth:`ik_residual`, m and rad mixed)."""
        target = np.asarray(target_pose, dtype=float)
        z_tool = rpy_matrix(target[3:])[:, 2]
        wrist = target[:3] - WRIST_OFFSET_M * z_tool
        distance = float(np.linalg.norm(wrist - SHOULDER_M))
        out = {"wrist_distance_m": distance, "max_reach_m": MAX_REACH_M}
        if distance > MAX_REACH_M + 1e-9:
            return {**out, "reachable": False, "residual": None}
        best = None
        # IK is local: try the given joints, then the ready pose, then the range centre
        ready = np.array([0.0, 0.0, 0.0, 0.0, np.pi / 2, 0.0])
        centre = (self.limits.lower + self.limits.upper) / 2
        for seed in (np.asarray(q_seed, float), ready, centre):
            q, ok = self.inverse_kinematics(target, seed, iterations=iterations, tol=1e-6)
            residual = float(np.linalg.norm(self.ik_residual(target, q)))
            if best is None or residual < best:
                best = residual
            if ok:
                return {**out, "reachable": True, "residual": residual}
        return {**out, "reachable": False, "residual": best}

    def singularity(self, q) -> dict:
        """Jacobian condition number at q and whether the arm is near a singularity
        (condition > NEAR_SINGULAR_CONDITION), with the wrist angle q5 [rad]."""
        cond = self.jacobian_condition(q)
        return {
            "condition_number": cond,
            "near_singular": bool(cond > NEAR_SINGULAR_CONDITION),
            "q5_rad": float(np.asarray(q, float)[4]),
        }


#: Shoulder (joint 2 axis) in base_link, the wrist-centre offset behind tool0, and the reach
#: from one to the other: read off the joint table (0.29 m up; 0.27 m upper arm; forearm
#: 0.302 m with 0.07 m offset; flange 0.072 m).
SHOULDER_M = np.array([0.0, 0.0, 0.29])
WRIST_OFFSET_M = 0.072
MAX_REACH_M = 0.27 + float(np.hypot(0.302, 0.07))
NEAR_SINGULAR_CONDITION = 100.0

_DEFAULT_MODEL: RobotModel | None = None


def default_model() -> RobotModel:
    """The project's IRB120 model, loaded once."""
    global _DEFAULT_MODEL
    if _DEFAULT_MODEL is None:
        _DEFAULT_MODEL = RobotModel()
    return _DEFAULT_MODEL
