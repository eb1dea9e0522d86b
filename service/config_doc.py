"""The configuration reference, generated from the models that check it.

`configuration_markdown()` renders the service settings (`settings.Settings`, environment
variables `CAS6D_*`) and every built-in estimator's `Options` model (what
`CAS6D_ESTIMATOR_OPTIONS` and the evaluation CLI's `--option` accept) as Markdown tables.
`python -m service config-doc -o docs/configuration.md` writes the committed copy; a test
checks that it is current.
"""

from __future__ import annotations

import json

from pydantic import BaseModel

from .estimators.base import available, estimator_class
from .settings import Settings

HEADER = """# Configuration

Generated from the settings and option models by `python -m service config-doc -o
docs/configuration.md`; do not edit by hand (a test checks that this file is current).

## Service settings

Environment variables (`python -m service serve --help` lists the flags that set them).
Invalid values stop the server at start with the reason.
"""

ESTIMATORS = """
## Estimator options

`CAS6D_ESTIMATOR_OPTIONS` is a JSON object of the configured estimator's options, and
`python -m service.evaluate ... --option KEY=VALUE` sets one (VALUE in JSON, or a plain
string).  Unknown keys and values out of range are refused: the server does not start and
the evaluation does not run, with one line naming the option.  The query's own `options`
(`top_k`, `stages`, `prior_pose`, `overlay`) are the API's, in `openapi.yaml`.
"""

_BOUNDS = (("minimum", ">= {}"), ("exclusiveMinimum", "> {}"), ("maximum", "<= {}"),
           ("exclusiveMaximum", "< {}"))


def _type(prop: dict, refs: dict[str, str]) -> str:
    """A JSON-schema property's type in words, with its bounds; `refs` names the nested
    models (`$defs`) in words."""
    if "$ref" in prop:
        name = prop["$ref"].rsplit("/", 1)[-1]
        return f"object: {refs.get(name, name)}"
    if "anyOf" in prop:
        return " or ".join(_type(p, refs) for p in prop["anyOf"])
    if "enum" in prop:
        return "one of " + ", ".join(f"`{json.dumps(v)}`" for v in prop["enum"])
    if "const" in prop:
        return f"`{json.dumps(prop['const'])}`"
    kind = prop.get("type", "any")
    if kind == "array":
        items = prop.get("items") or {}
        if "prefixItems" in prop:
            return "[" + ", ".join(_type(p, refs) for p in prop["prefixItems"]) + "]"
        kind = f"list of {_type(items, refs)}" if items else "list"
        if prop.get("minItems"):
            kind = f"non-empty {kind}"
    bounds = [fmt.format(prop[k]) for k, fmt in _BOUNDS if k in prop]
    return kind + (f" ({', '.join(bounds)})" if bounds else "")


def _default(value) -> str:
    if value is None:
        return "null"
    return f"`{json.dumps(value, separators=(', ', ': '))}`"


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def field_table(model: type[BaseModel], name_of=lambda k: f"`{k}`",
                refs: dict[str, str] | None = None) -> str:
    """One Markdown row per field of `model`: name, type and bounds, default, description.
    `refs`: nested models by class name -> how to name them."""
    schema = model.model_json_schema()
    refs = refs or {}
    rows = ["| name | type | default | description |", "|---|---|---|---|"]
    for key, prop in schema["properties"].items():
        field = model.model_fields[key]
        if field.default_factory is not None:
            default = field.default_factory()
            default = (default.model_dump(mode="json") if isinstance(default, BaseModel)
                       else default)
            shown = "its defaults" if isinstance(default, dict) else _default(default)
        else:
            shown = _default(prop.get("default", field.default))
        if prop.get("writeOnly"):
            shown = "unset"
        rows.append(f"| {name_of(key)} | {_cell(_type(prop, refs))} | {_cell(shown)} | "
                    f"{_cell(prop.get('description', ''))} |")
    return "\n".join(rows) + "\n"


def builtin_estimators() -> list[str]:
    """The registered estimators that ship with the service (not test or training ones)."""
    return [n for n in available() if estimator_class(n).__module__.startswith("service.")]


def configuration_markdown() -> str:
    parts = [HEADER, "\n", field_table(Settings, lambda k: f"`CAS6D_{k.upper()}`"), ESTIMATORS]
    names = builtin_estimators()
    refs = {estimator_class(n).Options.__name__: f"`{n}` options (its table)" for n in names}
    for name in names:
        opts = estimator_class(name).Options
        doc = " ".join((opts.__doc__ or "").split())
        parts += [f"\n### `{name}`\n\n", f"{doc}\n\n" if doc else "",
                  field_table(opts, refs=refs)]
    return "".join(parts)
