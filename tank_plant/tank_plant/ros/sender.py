"""A subscription whose callback also gets each message's publisher GID.

The message info rclpy 7.1 (Jazzy) gives a callback holds the timestamps and sequence
numbers only, not the publisher's GID that rmw reports with every message
(``rmw_message_info_t.publisher_gid``). :class:`SubscriptionWithSender` is a waitable
of its own (both the SingleThreadedExecutor and the EventsExecutor dispatch it) holding
an rcl subscription made as ``Node.create_subscription`` makes it; it takes each message
serialized with ``rcl_take_serialized_message`` through ctypes (librcl, loaded with
rclpy), so the GID comes with it, and deserializes it with rclpy. The GID is the 16 bytes
``get_publishers_info_by_topic`` reports as the publisher's ``endpoint_gid``.
"""
from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import Any

from rclpy.executors import await_or_execute
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message
from rclpy.type_support import check_is_valid_msg_type
from rclpy.waitable import NumberOfEntities, Waitable

#: rmw's RMW_GID_STORAGE_SIZE (Jazzy).
GID_SIZE = 16
#: rcl return codes (rcl/types.h).
RCL_RET_OK, RCL_RET_SUBSCRIPTION_TAKE_FAILED = 0, 401
#: Initial capacity of the buffer a message is taken into [bytes]; rmw grows it as needed.
INITIAL_CAPACITY = 64


class _Allocator(ctypes.Structure):  # rcutils_allocator_t
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p), ("reallocate", ctypes.c_void_p),
                ("zero_allocate", ctypes.c_void_p), ("state", ctypes.c_void_p)]


class _SerializedMessage(ctypes.Structure):  # rcutils_uint8_array_t = rcl_serialized_message_t
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


class _Gid(ctypes.Structure):  # rmw_gid_t
    _fields_ = [("implementation_identifier", ctypes.c_char_p), ("data", ctypes.c_uint8 * GID_SIZE)]


class _MessageInfo(ctypes.Structure):  # rmw_message_info_t
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64), ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


def _libraries() -> tuple[ctypes.CDLL, ctypes.CDLL]:
    """librcl and librcutils, as rclpy loaded them, with the signatures used here."""
    rcl, rcutils = ctypes.CDLL("librcl.so"), ctypes.CDLL("librcutils.so")
    rcl.rcl_take_serialized_message.argtypes = [ctypes.c_void_p, ctypes.POINTER(_SerializedMessage),
                                                ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
    rcl.rcl_take_serialized_message.restype = ctypes.c_int
    rcutils.rcutils_get_default_allocator.restype = _Allocator
    rcutils.rcutils_uint8_array_init.argtypes = [ctypes.POINTER(_SerializedMessage), ctypes.c_size_t,
                                                 ctypes.POINTER(_Allocator)]
    rcutils.rcutils_uint8_array_fini.argtypes = [ctypes.POINTER(_SerializedMessage)]
    rcutils.rcutils_reset_error.argtypes = []
    return rcl, rcutils


class SubscriptionWithSender(Waitable):
    """A subscription of ``node`` to ``topic`` calling ``callback(msg, gid)`` per message,
    ``gid`` the publisher's GID (bytes). Destroy it with :meth:`destroy` before the node."""

    def __init__(self, node: Node, msg_type: type, topic: str, qos: QoSProfile,
                 callback: Callable[[Any, bytes], None]) -> None:
        super().__init__(node.default_callback_group)
        self._rcl, self._rcutils = _libraries()
        check_is_valid_msg_type(msg_type)  # imports the type support
        with node.handle:
            self.handle = _rclpy.Subscription(node.handle, msg_type, topic, qos.get_c_qos_profile())
        self.msg_type, self.callback = msg_type, callback
        self._buffer = _SerializedMessage()
        allocator = self._rcutils.rcutils_get_default_allocator()
        if self._rcutils.rcutils_uint8_array_init(ctypes.byref(self._buffer), INITIAL_CAPACITY,
                                                  ctypes.byref(allocator)) != RCL_RET_OK:
            raise MemoryError("cannot allocate the buffer of a subscription")
        self._index: int | None = None
        self._ready = False
        self._node = node
        node.add_waitable(self)

    @property
    def topic_name(self) -> str:
        return self.handle.get_topic_name()

    def get_publisher_count(self) -> int:
        return self.handle.get_publisher_count()

    def take(self) -> tuple[Any, bytes] | None:
        """The next message and its publisher's GID, or None if there is none."""
        info = _MessageInfo()
        with self.handle:
            ret = self._rcl.rcl_take_serialized_message(self.handle.pointer, ctypes.byref(self._buffer),
                                                        ctypes.byref(info), None)
        if ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED:
            return None
        if ret != RCL_RET_OK:
            self._rcutils.rcutils_reset_error()
            raise RuntimeError(f"rcl_take_serialized_message on {self.topic_name} failed: return code {ret}")
        data = ctypes.string_at(self._buffer.buffer, self._buffer.buffer_length)
        return deserialize_message(data, self.msg_type), bytes(info.publisher_gid.data)

    # -- the Waitable API ---------------------------------------------------------------
    def __enter__(self) -> None:
        self.handle.__enter__()

    def __exit__(self, *exc) -> None:
        self.handle.__exit__(*exc)

    def get_num_entities(self) -> NumberOfEntities:
        return NumberOfEntities(num_subs=1)

    def add_to_wait_set(self, wait_set) -> None:
        self._index = wait_set.add_subscription(self.handle)

    def is_ready(self, wait_set) -> bool:
        if self._index is not None and wait_set.is_ready("subscription", self._index):
            self._ready = True
        return self._ready

    def take_data(self) -> tuple[Any, bytes] | None:
        self._ready = False
        return self.take()

    async def execute(self, taken_data) -> None:
        if taken_data is not None:
            await await_or_execute(self.callback, *taken_data)

    def destroy(self) -> None:
        self._node.remove_waitable(self)
        self.handle.destroy_when_not_in_use()
        self._rcutils.rcutils_uint8_array_fini(ctypes.byref(self._buffer))
