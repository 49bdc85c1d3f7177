"""``--test-instances FILE``: the JSON document of named test instances, validated."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from dpt_jax.envs import acrobot, hiv, navigation


def parse_instances(
    doc: Any, kind: str, perturb: Callable[[dict[str, float]], Any] | None = None
) -> list[dict[str, Any]]:
    """Validate a ``--test-instances`` document: a non-empty JSON list of instances.

    HIV and Acrobot entries (and any family's, given its ``perturb(deltas) -> params``) are
    ``{"name": str, "perturbation": {field: delta}}``; navigation entries are ``{"name": str,
    "theta": 0 | 1}``. Raises ``ValueError`` naming the bad entry and field; builds each instance's
    parameters, so every check the parameter classes make applies.
    """
    if not isinstance(doc, list) or not doc:
        raise ValueError("expected a non-empty JSON list of instances")
    out = []
    for i, entry in enumerate(doc):
        where = f"instance {i}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
        name = entry.get("name", f"instance_{i}")
        if not isinstance(name, str) or not name:
            raise ValueError(f"{where}: 'name' must be a non-empty string")
        where = f"instance {i} ({name!r})"
        if kind == "navigation":
            extra = set(entry) - {"name", "theta"}
            if extra:
                raise ValueError(f"{where}: unknown field(s) {sorted(extra)}; expected 'theta'")
            if "theta" not in entry:
                raise ValueError(f"{where}: missing field 'theta'")
            try:
                navigation.NavParams(theta=entry["theta"])
            except (ValueError, TypeError) as err:
                raise ValueError(f"{where}: {err}") from err
            out.append({"name": name, "theta": int(entry["theta"])})
            continue
        extra = set(entry) - {"name", "perturbation"}
        if extra:
            raise ValueError(f"{where}: unknown field(s) {sorted(extra)}; expected 'perturbation'")
        pert = entry.get("perturbation", {})
        if not isinstance(pert, dict):
            raise ValueError(f"{where}: 'perturbation' must be an object of field: delta")
        if perturb is None:
            defaults = {"hiv": hiv.HIVParams, "acrobot": acrobot.AcrobotParams}
            if kind not in defaults:  # a family of one's own: its fields are its own
                raise ValueError(
                    f"the {kind!r} family has no perturb to build its instances with: give its "
                    "ExperimentSpec parse_instances=lambda doc: parse_instances(doc, NAME, "
                    "perturb=...)"
                )
            perturb = defaults[kind]().perturb
        try:
            for field, value in pert.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    raise ValueError(f"perturbation of {field} must be a number, got {value!r}")
            perturb(pert)
        except (ValueError, TypeError) as err:
            raise ValueError(f"{where}: {err}") from err
        out.append({"name": name, "perturbation": dict(pert)})
    names = [e["name"] for e in out]
    if len(set(names)) != len(names):
        raise ValueError("instance names must be unique")
    return out
