"""``[services.viz]`` of the rig config: its own module, so a config check needs no Rerun."""

from __future__ import annotations

import ipaddress
from typing import Annotated, Literal

import msgspec

from rigcore.config import Range


class VizSettings(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """``[services.viz]`` of the rig config."""

    scene_rate_hz: Annotated[float, Range(0.1, 1000.0)] = 10.0
    """Most scene frames per stream per second of sim time [Hz]. Each frame is a few small chunks, and
    Rerun's gRPC server keeps a little of every chunk beyond its ``grpc_memory_mib``: at 20 Hz the viz
    grew about 12 MB an hour with the server and not at all without it (``python -m bench.viz_bench
    --serve``), at 5 Hz 0.4 MB in six minutes. 10 Hz is 2 cm of the trailer at 0.2 m/s."""
    scalar_rate_hz: Annotated[float, Range(0.1, 1000.0)] = 50.0
    """Most rows per scalar series per second of sim time [Hz]."""
    live: Literal["serve", "viewer", "none"] = "serve"
    """The live view: ``serve`` Rerun's gRPC on ``grpc_host:grpc_port`` (or, when a viewer or server
    already listens there, stream to it); ``viewer``: spawn a native viewer; ``none``: the .rrd only.
    ``--viewer`` and ``--no-serve`` on the command line win."""
    grpc_host: str = "127.0.0.1"
    """Address the gRPC server listens on: loopback by default; a machine's own address (e.g.
    ``192.168.1.20``) to be watched from another; never a wildcard (every interface)."""
    grpc_port: Annotated[int, Range(1, 65535)] = 9876
    """Port of the gRPC server or of the spawned viewer."""
    grpc_memory_mib: Annotated[int, Range(1, 1024)] = 8
    """What the gRPC server keeps of the stream for a viewer that connects late [MiB]; the oldest goes
    first, the static scene is always kept. The rig's stream is about 15 MB a minute (the .rrd's rate),
    so 8 MiB is the last half minute; it is also how much the viz grows over a run (Rerun's default is
    1 GiB, an hour of growth)."""
    flush_period_ms: Annotated[float, Range(1.0, 60_000.0)] = 100.0
    """Buffered scalars are sent at least this often [ms; wall clock]."""
    status_period_ms: Annotated[float, Range(10.0, 60_000.0)] = 1000.0
    """ServiceStatus period [ms; wall clock]."""
    queue_capacity: Annotated[int, Range(1, 1_000_000)] = 100_000
    """Samples waiting for the worker; beyond this the newest are dropped."""
    batch_rows: Annotated[int, Range(1, 100_000)] = 64
    """Rows per ``send_columns`` batch of one series."""

    def __post_init__(self) -> None:
        try:
            addr = ipaddress.ip_address(self.grpc_host)
        except ValueError:
            raise ValueError(f"grpc_host: {self.grpc_host!r} is not an IP address, e.g. 127.0.0.1") from None
        if addr.is_unspecified:
            raise ValueError(f"grpc_host: {self.grpc_host} listens on every interface; name the address")
