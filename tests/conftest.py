from __future__ import annotations

import pytest

from hil.processes import free_udp_port as _free_udp_port


@pytest.fixture
def free_udp_port() -> int:
    return _free_udp_port()
