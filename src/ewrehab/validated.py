"""The base of every validated parameter set: a frozen pydantic model whose invalid values raise
a one-line :class:`~ewrehab.errors.UserInputError` (which the CLI turns into exit code 2)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import UserInputError


class ValidatedModel(BaseModel):
    """Frozen, no unknown fields, no NaN or inf; the first validation error becomes one line."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) + ": " if err["loc"] else ""
            value = err.get("input")
            # a scalar is quoted; a whole configuration (a model-level check) is not printed
            got = f" (got {value!r})" if isinstance(value, (str, int, float, bool, type(None))) else ""
            raise UserInputError(f"invalid {type(self).__name__}: {loc}{err['msg']}{got}") from None
