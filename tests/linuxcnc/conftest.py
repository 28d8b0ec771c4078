"""LinuxCNC tests run the real linuxcnc-uspace package; they skip only where it cannot run."""

from __future__ import annotations

import pytest

from tests.linuxcnc.machine import unavailable_reason


@pytest.fixture(scope="session")
def linuxcnc_ok() -> None:
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
