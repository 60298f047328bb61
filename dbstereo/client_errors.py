"""The error a client raises for an answer other than 200, shared by the HTTP client (client.py)
and the stream client (stream_client.py) so that neither imports the other."""

from __future__ import annotations


class StereoError(Exception):
    """An answer other than 200: ``type`` is the problem type ("/problems/queue-full"), ``slug``
    its last part, ``status`` the HTTP status, ``detail`` the server's explanation."""

    def __init__(self, status: int, type_: str, title: str, detail: str) -> None:
        super().__init__(f"{status} {type_}: {detail}")
        self.status, self.type, self.title, self.detail = status, type_, title, detail

    @property
    def slug(self) -> str:
        return self.type.rsplit("/", 1)[-1]


def from_problem(status: int, problem: dict) -> StereoError:
    """The error of an RFC 9457 problem document (missing fields left empty)."""
    return StereoError(int(problem.get("status", status) or status), str(problem.get("type", "")),
                       str(problem.get("title", "")), str(problem.get("detail", "")))
