"""How every training source's pressure labels meet the unit the model predicts: the plan (refusing
every silent mix of units) and the record a checkpoint and summary.json keep of each scale."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from hope_data.errors import HopeError
from hope_model.losses import UnitScales


@dataclass
class UnitPlan:
    """How every training source's pressure labels meet the unit the model predicts."""

    model_unit: str | None
    kinds: list[str]  # per source: "native" (already the model's unit), "fixed", "learned", "none" (no pressure)
    groups: list[int]  # per source: index into names (0 = the native sources, scale 1)
    names: list[str]  # per group: the source name (names[0] = "native")
    group_kinds: list[str]  # per group: "native", "fixed" or "learned"
    fixed: dict[int, float] = field(default_factory=dict)  # group -> recorded model units per label unit


def _source_kinds(infos, unit_scales: list) -> tuple[list[str], dict[str, float]]:
    """Per source, how its labels meet the model's unit ("none", "native", "fixed", "learned"), and
    the recorded scale of each source name given one; a spec that cannot be used is refused."""
    kinds, fixed_of_name, kind_of_name = [], {}, {}
    for info, spec in zip(infos, unit_scales):
        where = info.path or info.name
        if not info.has_pressure:
            kinds.append("none")
            continue
        if spec is None:
            kinds.append("native")
            continue
        if info.pressure_unit == "kPa":
            raise HopeError(f"{where}: field 'pressure_unit' is already 'kPa'; drop its unit_scale ({spec!r})")
        if spec == "learned":
            kind = "learned"
        elif isinstance(spec, (int, float)) and not isinstance(spec, bool) and math.isfinite(spec) and spec > 0:
            kind = "fixed"
            if fixed_of_name.setdefault(info.name, float(spec)) != float(spec):
                raise HopeError(f"{where}: unit_scale {spec} differs from another store of source {info.name!r} "
                                f"({fixed_of_name[info.name]})")
        else:
            raise HopeError(f"{where}: unit_scale is {spec!r}; expected null, 'learned' or a positive number (kPa per unit)")
        if kind_of_name.setdefault(info.name, kind) != kind:
            raise HopeError(f"{where}: source {info.name!r} is given both a learned and a recorded unit_scale")
        kinds.append(kind)
    return kinds, fixed_of_name


def _model_unit(infos, kinds: list[str]) -> str | None:
    """The unit the model predicts: kPa when any source is reconciled to it or already in it (then every
    native source must be kPa), else the one unit the native sources share."""
    native = [(i, info) for i, (info, k) in enumerate(zip(infos, kinds)) if k == "native"]
    reconciled = any(k in ("fixed", "learned") for k in kinds)
    if reconciled or any(info.pressure_unit == "kPa" for _, info in native):
        anchors = [info for _, info in native if info.pressure_unit == "kPa"] + [
            info for info, k in zip(infos, kinds) if k == "fixed"]
        for _, info in native:
            if info.pressure_unit != "kPa":
                raise HopeError(
                    f"{info.path or info.name}: field 'pressure_unit' is {info.pressure_unit!r} but the model trains in kPa "
                    "here; give this store unit_scale: learned (one learned kPa scale) or a number (kPa per unit, "
                    "a recorded conversion)")
        if "learned" in kinds and not anchors:
            raise HopeError("data.stores: a learned unit_scale needs at least one kPa store (or a recorded unit_scale) "
                            "to fix what a kPa is; none is given")
        return "kPa"
    units = sorted({str(info.pressure_unit) for _, info in native})
    if len(units) > 1:
        listing = ", ".join(f"{info.path or info.name}={info.pressure_unit}" for _, info in native)
        raise HopeError(f"data.stores: field 'pressure_unit' differs between sources ({listing}); "
                        "give the non-kPa stores a unit_scale")
    return native[0][1].pressure_unit if native else None


def plan_units(infos, unit_scales: list) -> UnitPlan:
    """Refuse every silent mix of units; say which store and field to change."""
    kinds, fixed_of_name = _source_kinds(infos, unit_scales)
    model_unit = _model_unit(infos, kinds)
    names, group_kinds, groups, fixed = ["native"], ["native"], [], {}
    for info, kind in zip(infos, kinds):
        if kind in ("fixed", "learned"):
            if info.name not in names:
                names.append(info.name)
                group_kinds.append(kind)
            g = names.index(info.name)
            if kind == "fixed":
                fixed[g] = fixed_of_name[info.name]
            groups.append(g)
        else:
            groups.append(0)
    return UnitPlan(model_unit, kinds, groups, names, group_kinds, fixed)


def unit_record(plan: UnitPlan, infos, unit_scales: UnitScales, initial: list[float]) -> tuple[dict, dict]:
    """checkpoint['unit_scales'][source] (model units per label unit) and how each was reconciled
    (`initial`: each group's starting scale, recorded for the learned ones)."""
    per_group = unit_scales.per_group().detach().cpu().double().tolist()
    scales, how = {}, {}
    for info, k, g in zip(infos, plan.kinds, plan.groups):
        if k == "none":
            continue
        scales[info.name] = per_group[g]
        how[info.name] = {"store_unit": info.pressure_unit, "model_unit": plan.model_unit,
                          "how": {"native": "native", "fixed": "recorded", "learned": "learned"}[k],
                          "scale": per_group[g], **({"initial": initial[g]} if k == "learned" else {})}
    return scales, how
