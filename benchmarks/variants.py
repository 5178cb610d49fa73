"""The timed variants: controller x NMPC method x QP back end, as ``MPCConfig`` overrides."""

from __future__ import annotations

from dataclasses import dataclass, field, fields

from mpclab.core.controllers import MPCConfig


@dataclass(frozen=True)
class Variant:
    key: str
    controller: str
    family: str  # key of protocol.TARGET_MEDIAN_S
    overrides: dict = field(default_factory=dict)

    def config(self) -> MPCConfig:
        return MPCConfig(**self.overrides)

    def description(self) -> dict:
        cfg = self.config()
        return {
            "controller": self.controller,
            "nmpc_method": cfg.nmpc_method if self.controller == "nmpc" else None,
            "qp_solver": None if self.family == "nmpc-ipopt" else cfg.qp_solver,
            "overrides": dict(self.overrides),
        }


def _variants() -> tuple[Variant, ...]:
    out = []
    for family, controller, method in (
        ("lmpc", "lmpc", None),
        ("ampc", "ampc", None),
        ("nmpc-rti", "nmpc", "rti"),
        ("nmpc-sqp", "nmpc", "sqp"),
    ):
        for solver in ("daqp", "osqp"):
            kw = {"qp_solver": solver}
            if method:
                kw["nmpc_method"] = method
            out.append(Variant(f"{family}/{solver}", controller, family, kw))
    out.append(Variant("nmpc-ipopt", "nmpc", "nmpc-ipopt", {"nmpc_method": "ipopt"}))
    return tuple(out)


VARIANTS = _variants()
VARIANT_BY_KEY = {v.key: v for v in VARIANTS}


def _has_config_field(name: str) -> bool:
    return name in {f.name for f in fields(MPCConfig)}


def dompc_shaped_overrides() -> dict:
    """MPCConfig overrides that give our NMPC do-mpc's problem shape here: all 5 moves free
    (control horizon = prediction horizon) and wrapped rpy angle errors."""
    kw = {"control_horizon": MPCConfig().prediction_horizon}
    if _has_config_field("orientation_error"):
        kw["orientation_error"] = "rpy"
    return kw


#: Our RTI in do-mpc's problem shape (comparison only, see README.md).
RTI_M5 = Variant(
    "nmpc-rti-m5/daqp",
    "nmpc",
    "nmpc-rti",
    {"qp_solver": "daqp", "nmpc_method": "rti", **dompc_shaped_overrides()},
)
