"""Exception types shared by every module.

Each error names the file or argument at fault and what was expected, so the
CLI can print it as one line without a traceback.
"""

from __future__ import annotations


def with_source(source: object, problem: str) -> str:
    """``"<source>: <problem>"``, naming `source` once even when `problem` already does.

    A problem that already begins with the source, as the text of a
    `FrameError` does (``"a.png: file is empty"``, or ``"s.tif [page 3]:
    ..."`` for a page of ``s.tif``), is returned as it is, so that a line built
    from a file name and an error names the file once.

    Examples
    --------
    >>> with_source("a.png", "file is empty")
    'a.png: file is empty'
    >>> with_source("a.png", "a.png: file is empty")
    'a.png: file is empty'
    """
    name = str(source)
    if problem == name or (
        problem.startswith(name) and problem[len(name) : len(name) + 1] in ": ["
    ):
        return problem
    return f"{name}: {problem}"


class MicrodepthError(Exception):
    """Base class of every error microdepth raises on purpose."""


class InputError(MicrodepthError, ValueError):
    """Bad input data: an unreadable file, a wrong shape, a non-finite value."""


class FrameError(InputError):
    """A frame file or array that cannot be used, with the file named."""

    def __init__(self, source: object, problem: str) -> None:
        self.source = str(source)
        # the problem alone, also when it was given with the source in front
        self.problem = problem.removeprefix(f"{self.source}: ")
        super().__init__(with_source(self.source, problem))


class DatasetError(InputError):
    """A dataset on disk with one or more problems, all listed in the message."""

    def __init__(self, source: object, problems: list[str]) -> None:
        self.source = str(source)
        self.problems = list(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{self.source}: {len(self.problems)} problem(s) found:\n{lines}")


class ConfigError(MicrodepthError, ValueError):
    """An option with a value outside its allowed set or range."""


class FieldError(ConfigError):
    """A field of a record (an option, a checkpoint's metadata) outside its allowed values.

    ``field`` names it, ``expected`` says what it may hold and ``got`` is the
    value found, so a reader can name the file and the field in one line.
    """

    def __init__(self, field: str, expected: str, got: object) -> None:
        self.field = field
        self.expected = expected
        self.got = got
        super().__init__(f"{field} must be {expected}, got {got!r}")
