"""The one error type of scene loading: it names the file, the field and the problem."""

from __future__ import annotations


class SceneError(ValueError):
    """A scene document is invalid.

    ``str(err)`` is one line, ``FILE: FIELD: PROBLEM``, where FIELD is a path such as
    ``shapes[3].radius``.
    """

    def __init__(self, file: str | None, field: str, problem: str):
        self.file = file or "<scene>"
        self.field = field or "<root>"
        self.problem = problem
        super().__init__(f"{self.file}: {self.field}: {problem}")
