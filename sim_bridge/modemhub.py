"""Serial radio nodes: the radio hub with an emulated XBee modem behind each serial port.

:class:`SerialEndpoint` is a radio node's serial port (an inherited pty master ``fd:N``, a
device ``/dev/ttyUSB0,57600`` or a pyserial URL, :mod:`mavio.serialport`) with the byte
interface the hub needs: non-blocking read, write, a stable ``fileno`` for ``select``.

:class:`ModemHub` is a :class:`~sim_bridge.hub.RadioHub` whose serial nodes sit behind an
:class:`~sim_bridge.xbee.XBeeModem` each; UDP nodes (the ground station, companions left on
UDP) work exactly as before. Per cycle (the same calls as RadioHub)::

    read()      serial bytes are buffered per node, UDP datagrams are cut into frames
    submit(t)   packets the modems formed by t go on the air at their own times, then the
                bytes read are written into each modem's UART at t; UDP frames go on at t
    deliver(t)  deliveries to a serial node enter its modem's DO buffer; to a UDP node from
                a serial sender, the sender's byte stream is cut back into whole frames (a
                RADIO_STATUS among them is dropped, ``frames_dropped["radio_status"]``: a
                UDP node's RADIO_STATUS is the hub's own, RadioHub);
                bytes whose UART time has come are written to each serial port; RADIO_STATUS
                (txbuf from the modem's DI buffer) goes into each modem's DO buffer at 1 Hz

The medium never goes back in time: modem packets are sent in time order, and the medium is
polled up to each packet's time first (the deliveries are held for ``deliver``). The tlog
gets whole frames: what each serial node put on the air is cut back into frames by a
:class:`FrameStream`.
"""

from __future__ import annotations

import dataclasses

from mavio import guard
from mavio.link import MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2
from mavio.serialport import SerialOpenError, SerialPort, parse_serial_url

from .hub import MODEM_ONLY, MSG_RADIO_STATUS, RadioHub
from .radio import RadioMedium
from .udp import (MAVLINK1_STX, MAVLINK2_IFLAG_SIGNED, MAVLINK2_STX, EndpointAddressError, EndpointOpenError,
                  frame_header)
from .xbee import XBeeConfig, XBeeModem

MAX_HOST_BYTES_PER_CYCLE = 65536  # serial bytes buffered per node between two submits
MAX_STREAM_BYTES = 1024  # a FrameStream holding more without a whole frame drops it


class SerialEndpoint:
    """One radio node's serial port, opened by the caller (:func:`open_serial_endpoint`)."""

    mode = "serial"

    def __init__(self, port: SerialPort):
        self.port = port
        self.url = port.url
        self.peer: tuple[str, str] | None = None  # ("serial", url) once bytes arrived: the node is there
        self.received = 0  # reads that returned bytes
        self.sent = 0
        self.send_errors = 0
        self.undeliverable = 0

    def fileno(self) -> int:
        return self.port.fileno()

    def read_all(self, limit_bytes: int = MAX_HOST_BYTES_PER_CYCLE) -> bytes:
        """Every byte waiting now (non-blocking), at most ``limit_bytes``."""
        out = bytearray()
        while len(out) < limit_bytes:
            data = self.port.read()
            if not data:
                break
            out += data
        if out:
            self.received += 1
            self.peer = ("serial", self.url)
        return bytes(out)

    def send(self, data: bytes) -> bool:
        n = self.port.write(data)
        if n == len(data):
            self.sent += 1
            return True
        self.send_errors += 1
        return False

    def close(self) -> None:
        self.port.close()


def open_serial_endpoint(url: str, baud: int) -> SerialEndpoint:
    """Open a serial radio node: EndpointAddressError names a malformed connection string,
    EndpointOpenError one whose port cannot be opened."""
    try:
        spec = parse_serial_url(url)
    except SerialOpenError as exc:
        raise EndpointAddressError(str(exc)) from None
    if spec is None:
        raise EndpointAddressError(f"{url!r} is not a serial connection string (fd:N, DEVICE,BAUD or a "
                                   "pyserial URL such as socket://HOST:PORT)")
    try:
        return SerialEndpoint(SerialPort(spec, default_baud=baud))
    except SerialOpenError as exc:
        raise EndpointOpenError(str(exc)) from None


class FrameStream:
    """Cuts one sender's byte stream back into whole MAVLink frames (length, flags, known id
    and CRC checked by :func:`mavio.guard.frame_problem`); a candidate that fails costs one
    byte and the search goes on, so a frame mangled by an interleaved packet loses only itself."""

    def __init__(self):
        self._buf = bytearray()
        self.frames = 0
        self.skipped_bytes = 0

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out, i, n = [], 0, len(buf)
        while i < n:
            stx = buf[i]
            if stx == MAVLINK2_STX:
                if n - i < 10:
                    break
                size = 12 + buf[i + 1] + (13 if buf[i + 2] & MAVLINK2_IFLAG_SIGNED else 0)
            elif stx == MAVLINK1_STX:
                if n - i < 6:
                    break
                size = 8 + buf[i + 1]
            else:
                i += 1
                self.skipped_bytes += 1
                continue
            if n - i < size:
                break
            frame = bytes(buf[i:i + size])
            if guard.frame_problem(frame) is None:
                out.append(frame)
                i += size
            else:
                i += 1
                self.skipped_bytes += 1
        del buf[:i]
        if len(buf) > MAX_STREAM_BYTES:
            self.skipped_bytes += len(buf)
            buf.clear()
        self.frames += len(out)
        return out


class ModemHub(RadioHub):
    """A RadioHub with XBee-emulated serial nodes (see the module docstring).

    ``serial`` maps node id -> SerialEndpoint; the medium must hold every UDP and serial node."""

    def __init__(self, medium: RadioMedium, endpoints, serial, modem_config: XBeeConfig, tlog,
                 time_anchor_s: float, status_period_s: float = 1.0, **hub_options):
        super().__init__(medium, endpoints, tlog, time_anchor_s, status_period_s, **hub_options)
        both = set(self.endpoints) & set(serial)
        if both:
            raise ValueError(f"nodes {sorted(both)} have both a UDP and a serial endpoint")
        self.serial = dict(serial)
        self.modem_config = modem_config
        self.modems = {n: XBeeModem(modem_config) for n in self.serial}
        self._host_in = {n: bytearray() for n in self.serial}
        self._host_dropped = dict.fromkeys(self.serial, 0)
        self._air = {n: FrameStream() for n in self.serial}  # for the tlog
        self._streams: dict[tuple[int, int], FrameStream] = {}  # (UDP dst, serial src)
        self._held: list = []  # deliveries polled while sending modem packets
        self._modem_status_mav = {n: mavlink2.MAVLink(None, srcSystem=RADIO_SYSID,
                                                      srcComponent=MAV_COMP_ID_TELEMETRY_RADIO)
                                  for n in self.serial}
        self._next_modem_status_s = 0.0
        self.modem_packets = 0  # RF packets the modems put on the air
        self.last_txbuf = dict.fromkeys(self.serial, 100)

    @classmethod
    def from_hub(cls, hub: RadioHub, serial, modem_config: XBeeConfig, seed: int) -> "ModemHub":
        """Take over ``hub``'s UDP endpoints, tlog and settings and add the ``serial`` nodes
        on a new medium holding all of them (``hub`` must not be used afterwards)."""
        medium = RadioMedium(hub.medium.config, sorted(set(hub.endpoints) | set(serial)), seed)
        options: dict = {}
        if getattr(hub, "signer", None) is not None:
            options["signer"] = hub.signer
        if hasattr(hub, "max_pending_per_node"):
            options["max_pending_per_node"] = hub.max_pending_per_node
        new = cls(medium, hub.endpoints, serial, modem_config, hub.tlog, hub.time_anchor_s,
                  hub.status_period_s, **options)
        for name, value in vars(hub).items():  # hooks a caller set on the hub (e.g. tlog alarms)
            if name not in vars(new):
                setattr(new, name, value)
        return new

    # ------------------------------------------------------------ descriptors
    def fds(self) -> list[int]:
        return super().fds() + [ep.fileno() for ep in self.serial.values()]

    # ------------------------------------------------------------ cycle
    def read(self, ready=None) -> int:
        n = super().read(ready)
        # serial ports are read every pass: a pyserial port may hold bytes its descriptor
        # does not show (loop://, rfc2217's reader thread)
        for node, ep in self.serial.items():
            data = ep.read_all()
            if not data:
                continue
            buf = self._host_in[node]
            room = MAX_HOST_BYTES_PER_CYCLE - len(buf)
            buf += data[:max(0, room)]
            self._host_dropped[node] += max(0, len(data) - room)
            n += 1
        return n

    def drop_pending(self) -> int:
        n = super().drop_pending()
        for buf in self._host_in.values():
            n += bool(buf)
            buf.clear()
        return n

    def submit(self, t_s: float) -> int:
        sent = self._run_modems(t_s)
        for node, buf in self._host_in.items():
            if buf and node in self.muted:
                self.counters.frames_muted += 1
            elif buf:
                self.modems[node].host_write(bytes(buf), t_s)
            buf.clear()
        return sent + super().submit(t_s)

    def deliver(self, t_s: float) -> int:
        self._run_modems(t_s)
        got, self._held = self._held + self.medium.poll(t_s), []
        self._refresh_mac()
        n = sum(self._route(d) for d in got)
        self.counters.deliveries += n
        if t_s + 1e-9 >= self._next_modem_status_s:
            self._modem_status(t_s)
            while self._next_modem_status_s <= t_s + 1e-9:
                self._next_modem_status_s += self.status_period_s
        for node, ep in self.serial.items():
            data = self.modems[node].serial_output(t_s)
            if data:
                ep.send(data)
        return n + super().deliver(t_s)

    # ------------------------------------------------------------ internals
    def _run_modems(self, t_s: float) -> int:
        """Send every packet the modems form by ``t_s``, in time order (node order on ties)."""
        sent = 0
        while True:
            best = None
            for node, m in self.modems.items():
                te = m.next_packet_s()
                if te is not None and te <= t_s + 1e-12 and (best is None or te < best[0]):
                    best = (te, node)
            if best is None:
                return sent
            te, node = best
            t_air = max(te, self.medium.now_s)
            self._held += self.medium.poll(t_air)
            self._refresh_mac()
            modem = self.modems[node]
            payload = modem.take_packet(te)
            if payload is None:  # pragma: no cover - next_packet_s and take_packet agree
                return sent
            ok = self.medium.send(node, payload, t_air)
            modem.handed(ok)
            if not ok:
                self.counters.frames_refused += 1
                continue
            sent += 1
            self.modem_packets += 1
            for frame in self._air[node].feed(payload):
                self.counters.frames_on_air += 1
                self._log(frame, t_air)

    def _refresh_mac(self) -> None:
        for node, m in self.modems.items():
            m.mac_queue(self.medium.status(node).queue_frames)

    def _route(self, d) -> int:
        modem = self.modems.get(d.dst)
        if modem is not None:
            return int(modem.rf_receive(d.payload, d.t_delivered_s))
        ep = self.endpoints.get(d.dst)
        if ep is None:
            return 0
        if d.src not in self.modems:
            return int(ep.send(d.payload))
        stream = self._streams.get((d.dst, d.src))
        if stream is None:
            stream = self._streams[(d.dst, d.src)] = FrameStream()
        sent = 0
        for f in stream.feed(d.payload):
            if frame_header(f)[2] == MSG_RADIO_STATUS:  # another modem's report: not this node's
                guard.count(self.counters.frames_dropped, MODEM_ONLY)
                continue
            sent += int(ep.send(f))
        return sent

    def _modem_status(self, t_s: float) -> None:
        self._refresh_mac()
        for node, modem in self.modems.items():
            fields = self.medium.status(node).mavlink_fields()
            fields["txbuf"] = self.last_txbuf[node] = modem.txbuf_percent(t_s)
            mav = self._modem_status_mav[node]
            frame = bytes(mav.radio_status_encode(**fields).pack(mav))
            mav.seq = (mav.seq + 1) % 256
            modem.local_output(frame, t_s)
            self._log(frame, t_s)
            self.counters.status_sent += 1

    # ------------------------------------------------------------ report
    def stats(self) -> dict:
        out = super().stats()
        for node, ep in self.serial.items():
            st = self.medium.status(node)
            pc = ep.port.counters
            out["nodes"][str(node)] = {
                **{k: getattr(st, k) for k in st.__dataclass_fields__},
                "url": ep.url, "peer": list(ep.peer) if ep.peer else None,
                "serial": {"bytes_in": pc.bytes_in, "bytes_out": pc.bytes_out, "dropped_out": pc.dropped_out,
                           "disconnects": pc.disconnects, "reconnects": pc.reconnects,
                           "host_dropped_at_hub": self._host_dropped[node],
                           "last_txbuf": self.last_txbuf[node]},
                "modem": dict(vars(self.modems[node].counters)),
            }
        out["modem_packets"] = self.modem_packets
        out["xbee"] = dataclasses.asdict(self.modem_config)
        return out

    def close(self) -> None:
        try:
            super().close()
        finally:
            for ep in self.serial.values():
                ep.close()
