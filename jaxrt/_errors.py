"""The one error type of scene loading: it names the file, the field and the problem."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene document is invalid.

    ``str(err)`` is one line, ``FILE: FIELD: PROBLEM``, where FIELD is a path such as
    ``shapes[3].radius``.
    """

    def __init__(self, file: str | None, field: str, problem: str):
        self.file = _printable(file or "<scene>")
        self.field = _printable(field) or "<root>"
        self.problem = problem
        super().__init__(f"{self.file}: {self.field}: {_printable(problem)}")


def _printable(text: str) -> str:
    """``text`` with control characters escaped (a field named ``"\\n"`` in a document keeps the
    message on one line)."""
    return text if text.isprintable() else text.encode("unicode_escape").decode("ascii")
