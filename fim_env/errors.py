"""The one error family for bad input data."""

from __future__ import annotations

from os import PathLike


class FiMDataError(ValueError):
    """Bad or unusable input data.

    Every instance names the file it came from, the field that was wrong and what was expected, so that a
    batch job can log it and move on.

    Args:
        file: The file being read (or a scene id when there is no file).
        field: The column, key or array that was wrong.
        expected: What the reader expected to find there.
        found: What it found instead (optional).
    """

    def __init__(
        self,
        file: str | PathLike[str] | None,
        field: str,
        expected: str,
        found: str | None = None,
    ) -> None:
        self.file = None if file is None else str(file)
        self.field = field
        self.expected = expected
        self.found = found
        where = self.file if self.file is not None else "<in-memory>"
        message = f"{where}: field {field!r}: expected {expected}"
        if found is not None:
            message += f", found {found}"
        super().__init__(message)

    def __reduce__(self):  # keeps the error picklable across multiprocessing workers
        return (type(self), (self.file, self.field, self.expected, self.found))
