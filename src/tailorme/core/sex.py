"""The one ``Sex`` type: the two shipped models and the two Anny populations."""

from __future__ import annotations

from enum import Enum

from ..errors import InvalidInputError


class Sex(str, Enum):
    """``"female"`` or ``"male"``; compares equal to its string value."""

    FEMALE = "female"
    MALE = "male"

    def __str__(self) -> str:
        return self.value

    @classmethod
    def parse(cls, value: "str | Sex") -> "Sex":
        """The Sex named by ``value`` (case-insensitive), else :class:`InvalidInputError`."""
        try:
            return cls(str(value).strip().lower())
        except ValueError:
            raise InvalidInputError(
                f"unknown sex {value!r} (use female or male)") from None


SEXES: tuple[str, ...] = tuple(s.value for s in Sex)
