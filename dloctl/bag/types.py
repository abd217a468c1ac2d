"""The message types of a dloctl bag: ROS 2 Humble's standard types plus dloctl's own (``dloctl_msgs``).

dloctl's own types are the ``.msg`` files shipped in ``dloctl/bag/msg/`` (package data), registered in a
rosbags ``Typestore`` under ``dloctl_msgs/msg/<Name>``; a bag carries their definitions, so any ROS 2
tool (Foxglove, ``ros2 bag``) decodes them without dloctl installed.
"""

from __future__ import annotations

import functools
from importlib import resources
from typing import Any

__all__ = ["MSG_PACKAGE", "OWN_TYPES", "typestore", "msg_definitions", "msgtype"]

MSG_PACKAGE = "dloctl_msgs"
OWN_TYPES = ("Gamma0", "Errors", "Stability", "Timing", "Event", "Record")


def msgtype(name: str) -> str:
    """The full ROS 2 name of one of dloctl's own types: ``dloctl_msgs/msg/<name>``."""
    return f"{MSG_PACKAGE}/msg/{name}"


def msg_definitions() -> dict[str, str]:
    """``{full type name: .msg text}`` of dloctl's own types, read from the package data."""
    folder = resources.files("dloctl.bag") / "msg"
    return {msgtype(name): (folder / f"{name}.msg").read_text(encoding="utf-8") for name in OWN_TYPES}


@functools.cache
def typestore() -> Any:
    """A rosbags ``Typestore`` with ROS 2 Humble's types and dloctl's own (built once per process)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    for name, text in msg_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store
