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
from functools import partial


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
    """sendmmsg of up to CAPACITY datagrams from `sock` to `address` (larger batches in turns).

    The datagrams are copied into one buffer of SLOT bytes a datagram, whose message headers and
    I/O vectors are set up once: a send writes two numbers a datagram and makes one foreign call
    (a ctypes pointer made per datagram cost as much as the system call)."""

    CAPACITY, SLOT = 64, 256  # a python-can datagram of a 64-byte CAN FD frame is under 200 bytes

    def __init__(self, sock: socket.socket, address: tuple):
        self.fd, self.address, self._sendto = sock.fileno(), address, sock.sendto
        self._name = ctypes.create_string_buffer(_sockaddr(sock.family, address))
        self._iov = (_IoVec * self.CAPACITY)()
        self._msgs = (_MMsgHdr * self.CAPACITY)()
        self._buffer = ctypes.create_string_buffer(self.CAPACITY * self.SLOT)
        base = ctypes.addressof(self._buffer)
        for i in range(self.CAPACITY):
            hdr = self._msgs[i].hdr
            hdr.name, hdr.namelen = ctypes.addressof(self._name), len(self._name.raw)
            hdr.iov, hdr.iovlen = ctypes.pointer(self._iov[i]), 1
            self._iov[i].base = base + i * self.SLOT
        self._lengths = memoryview(self._iov).cast("B").cast("Q")[1::2]  # each I/O vector's length field
        self._bytes = memoryview(self._buffer).cast("B")
        self._call = partial(_SENDMMSG, self.fd, self._msgs)

    def send(self, datagrams: list[bytes]) -> None:
        """All of `datagrams`, in order; OSError as sendto would raise it. Datagrams beyond CAPACITY,
        or longer than a SLOT (not a CAN frame), go one sendto at a time."""
        buffer, lengths, slot = self._bytes, self._lengths, self.SLOT
        n = 0
        for d in datagrams:
            size = len(d)
            if size > slot or n == self.CAPACITY:
                self._flush(n)
                n = 0
                if size > slot:
                    self._sendto(d, self.address)
                    continue
            at = n * slot
            buffer[at:at + size] = d
            lengths[n] = size
            n += 1
        self._flush(n)

    def _flush(self, n: int) -> None:
        sent = 0
        while sent < n:
            done = self._call(n, 0) if sent == 0 else _SENDMMSG(self.fd, ctypes.byref(self._msgs[sent]), n - sent, 0)
            if done < 0:
                err = ctypes.get_errno()
                raise OSError(err, f"sendmmsg: {os.strerror(err)}")
            sent += done


def batch(sock: socket.socket, address: tuple) -> Batch | None:
    """A Batch where the OS has sendmmsg, else None."""
    return Batch(sock, address) if _SENDMMSG is not None else None
