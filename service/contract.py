"""The strict request contract: a form field or query parameter that the route does not declare
is refused (422 unknown-field, naming it), never ignored. A misspelt ``fromat=npy`` or a
``calibration`` this version does not know would otherwise silently give another answer than
the caller asked for. The route's own declaration (FastAPI's dependant) is the list of what
it takes: one source of truth, nothing to keep in step. A form field sent twice is refused too
(422 invalid-parameter): which of two ``left`` files, or two ``rig`` names, was meant?"""

from __future__ import annotations

from fastapi import Request

from .problems import Problem


async def reject_unknown_fields(request: Request) -> None:
    """Router dependency: runs after FastAPI has read the form (``request.form()`` is cached)."""
    route = request.scope.get("route")
    dependant = getattr(route, "dependant", None)
    if dependant is None:
        return
    known_query = {p.alias for p in _flat(dependant, "query_params")}
    unknown = sorted(set(request.query_params) - known_query)
    where = "query parameter"
    if not unknown and request.headers.get("content-type", "").lower().startswith("multipart/form-data"):
        known_body = {p.alias for p in _flat(dependant, "body_params")}
        form = await request.form()
        unknown = sorted(set(form.keys()) - known_body)
        where = "form field"
    if not unknown and where == "form field":
        # A field sent twice is ambiguous (which 'left'?): refused instead of silently taking one.
        repeated = sorted({k for k in form if len(form.getlist(k)) > 1})
        if repeated:
            raise Problem("invalid-parameter", f"field(s) sent more than once: {', '.join(repeated)}")
    if unknown:
        names = ", ".join(repr(n) for n in unknown)
        raise Problem("unknown-field", f"unknown {where}{'s' if len(unknown) > 1 else ''} {names}; this route takes "
                                       f"{', '.join(sorted(known_body if where == 'form field' else known_query)) or 'none'}",
                      unknown=unknown)


def _flat(dependant, attr: str) -> list:
    out = list(getattr(dependant, attr))
    for sub in dependant.dependencies:
        out += _flat(sub, attr)
    return out
