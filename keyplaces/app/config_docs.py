"""The documented default configuration: YAML with each field's description as a comment.

Built from the pydantic models themselves (field descriptions, model docstrings), so the text
cannot drift from the code. `keyplaces config --dump` prints it; it loads back as the defaults.
"""

from __future__ import annotations

import textwrap

import yaml
from pydantic import BaseModel

INDENT = "  "
WIDTH = 100


def _comment(text: str, depth: int) -> list[str]:
    prefix = INDENT * depth + "# "
    return textwrap.wrap(" ".join(text.split()), width=WIDTH - len(prefix), initial_indent=prefix,
                         subsequent_indent=prefix) if text.strip() else []


def _summary_line(model: BaseModel) -> str:
    doc = type(model).__doc__ or ""
    return doc.strip().split("\n\n")[0]


def _leaf(name: str, value, depth: int) -> list[str]:
    # A one-element flow list, unwrapped: the value in flow style, quoted where YAML needs it.
    text = yaml.safe_dump([value], default_flow_style=True, sort_keys=False, width=10**6).strip()[1:-1]
    return [f"{INDENT * depth}{name}: {text}"]


def _model_lines(model: BaseModel, depth: int) -> list[str]:
    lines: list[str] = []
    dumped = model.model_dump(mode="json")
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            if lines:
                lines.append("")
            lines += _comment(field.description or _summary_line(value), depth)
            if field.description and _summary_line(value):
                lines += _comment(_summary_line(value), depth)
            lines.append(f"{INDENT * depth}{name}:")
            lines += _model_lines(value, depth + 1)
        else:
            lines += _comment(field.description or "", depth)
            lines += _leaf(name, dumped[name], depth)
    return lines


def documented_yaml(model: BaseModel, title: str | None = None) -> str:
    """YAML of `model`'s values, each preceded by its field's description as a comment."""
    header = _comment(title or _summary_line(model), 0)
    return "\n".join(header + _model_lines(model, 0)).lstrip("\n") + "\n"


def documented_default_config() -> str:
    """The default `KeyplacesConfig`, documented."""
    from keyplaces.mapping.config import KeyplacesConfig

    return documented_yaml(KeyplacesConfig(), "keyplaces configuration: the defaults. Pass a file with any "
                           "subset of these keys to `keyplaces run -c FILE`.")
