"""Synthetic EuRoC sequences that replay real flights (or generated ones): ``generate`` is
the recipe, ``default`` the built-in sequence."""

from typing import Literal

ImuKind = Literal["synthetic", "real"]  # the IMU of a generated sequence: made from the motion, or copied
