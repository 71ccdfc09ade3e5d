"""Where a recording goes (rerun's sinks) and what it is about, as typed values: no rerun, no argparse."""

from __future__ import annotations

from dataclasses import dataclass

GRPC_PORT = 9876  # rerun's defaults
WEB_PORT = 9090
DEFAULT_URL = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"
DEFAULT_VERTICAL_SCALE = 4.0


@dataclass(frozen=True)
class RerunOptions:
    """rerun's flags (--save, --connect, --url, --serve, --stdout) and this bench's own."""

    save: str | None = None
    connect: bool = False
    url: str | None = None
    serve: bool = False
    stdout: bool = False
    recording_id: str | None = None
    bind: str = "127.0.0.1"
    serve_port: int = GRPC_PORT
    web_viewer_port: int = WEB_PORT
    vertical_scale: float | None = None  # the plant's 3D view only

    @property
    def enabled(self) -> bool:
        return bool(self.save or self.connect or self.serve or self.stdout or self.url)


@dataclass(frozen=True)
class RunContext:
    """What the recorded run is: shown in the viewer's texts and used for its defaults."""

    law: str | None = None
    lockstep: bool = False
    dt_s: float | None = None
    duration_s: float | None = None
    bus: str | None = None
