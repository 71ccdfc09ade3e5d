"""Several UDP datagrams to one address in one system call (Linux sendmmsg(2), through ctypes).

A node's frames of one step, sent one `sendto` at a time, wake a peer blocked on the bus at the
first and, on a machine with more work than cores, let it preempt the sender for each of them;
handed to the kernel together, they are all queued before the sender returns to user space. The
datagrams are python-can's, one frame each, as before: nothing changes on the wire. Where there is
no sendmmsg (not Linux), `Batch` is None and the frames go out one sendto at a time.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import socket
import struct


class _IoVec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.POINTER(_IoVec)),
                ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                ("flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("hdr", _MsgHdr), ("len", ctypes.c_uint)]


def _libc_sendmmsg():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.sendmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(_MMsgHdr), ctypes.c_uint, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_SENDMMSG = _libc_sendmmsg()


def _sockaddr(family: int, address: tuple) -> bytes:
    host, port = address[0], address[1]
    if family == socket.AF_INET6:
        return struct.pack("=H", socket.AF_INET6) + struct.pack("!HI", port, 0) + socket.inet_pton(family, host) \
            + struct.pack("=I", 0)
    return struct.pack("=H", socket.AF_INET) + struct.pack("!H", port) + socket.inet_pton(family, host) + bytes(8)


class Batch:
    """sendmmsg of up to CAPACITY datagrams from `sock` to `address` (larger batches in turns)."""

    CAPACITY = 64

    def __init__(self, sock: socket.socket, address: tuple):
        self.fd = sock.fileno()
        self._name = ctypes.create_string_buffer(_sockaddr(sock.family, address))
        self._iov = (_IoVec * self.CAPACITY)()
        self._msgs = (_MMsgHdr * self.CAPACITY)()
        for i in range(self.CAPACITY):
            hdr = self._msgs[i].hdr
            hdr.name, hdr.namelen = ctypes.addressof(self._name), len(self._name.raw)
            hdr.iov, hdr.iovlen = ctypes.pointer(self._iov[i]), 1

    def send(self, datagrams: list[bytes]) -> None:
        """All of `datagrams`, in order; OSError as sendto would raise it."""
        for start in range(0, len(datagrams), self.CAPACITY):
            chunk = datagrams[start:start + self.CAPACITY]
            keep = [ctypes.c_char_p(d) for d in chunk]  # pointers into the bytes objects, alive for the call
            for iov, d, pointer in zip(self._iov, chunk, keep):
                iov.base, iov.len = ctypes.cast(pointer, ctypes.c_void_p).value, len(d)
            sent = 0
            while sent < len(chunk):
                n = _SENDMMSG(self.fd, ctypes.byref(self._msgs[sent]), len(chunk) - sent, 0)
                if n < 0:
                    err = ctypes.get_errno()
                    raise OSError(err, f"sendmmsg: {os.strerror(err)}")
                sent += n


def batch(sock: socket.socket, address: tuple) -> Batch | None:
    """A Batch where the OS has sendmmsg, else None."""
    return Batch(sock, address) if _SENDMMSG is not None else None
