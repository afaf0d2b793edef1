"""``result.json`` from a stage's typed report: :func:`fields_json` (the report dataclasses of
:mod:`.fusion` and :mod:`.structured_light_report` use it, so a field added to a report is in
the file without a second edit)."""

from __future__ import annotations

from dataclasses import fields

__all__ = ["fields_json"]


def fields_json(report, *, optional: tuple = (), first: tuple = ()) -> dict:
    """A frozen report dataclass as ``result.json`` holds it: its fields in their order (those
    named in ``first`` ahead), the ``optional`` ones left out where they are None."""
    names = list(first) + [f.name for f in fields(report) if f.name not in first]
    out = {}
    for name in names:
        value = getattr(report, name)
        if not (name in optional and value is None):
            out[name] = value
    return out
