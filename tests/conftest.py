from __future__ import annotations

from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def read_mcap():
    """Read a recording with rosbags (an independent reader): {topic: [(msgtype, raw cdr, message)]}."""

    def read(path: Path, deserialize: bool = True) -> dict[str, list]:
        out: dict[str, list] = {}
        with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            for conn, _t, raw in reader.messages():
                msg = reader.deserialize(raw, conn.msgtype) if deserialize else None
                out.setdefault(conn.topic, []).append((conn.msgtype, bytes(raw), msg))
        return out

    return read
