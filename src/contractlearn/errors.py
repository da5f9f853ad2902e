"""User-facing errors. The CLI prints them as one line and exits non-zero, without a traceback."""

from __future__ import annotations


class ContractLearnError(Exception):
    """Base class of every error the CLI reports as a user error."""


class InputError(ContractLearnError, ValueError):
    """Bad input: names the file (or source), the field and what was expected."""

    def __init__(self, source: str, field: str | None, problem: str):
        self.source, self.field, self.problem = str(source), field, problem
        where = f"{self.source}: field {field!r}" if field is not None else self.source
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # so that it crosses from a worker process as itself
        return type(self), (self.source, self.field, self.problem)


class CheckpointError(InputError):
    """A checkpoint that is missing, corrupt, of another format version or of other dimensions."""


class TrainingDiverged(ContractLearnError, RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept."""


class MissingExtra(ContractLearnError, ImportError):
    """An optional dependency is not installed."""

    def __init__(self, extra: str, package: str):
        self.extra, self.package = extra, package
        super().__init__(
            f"this needs the optional extra {extra!r} ({package} is not installed); "
            f"install it with: pip install 'contractlearn[{extra}]'"
        )

    def __reduce__(self):
        return type(self), (self.extra, self.package)
