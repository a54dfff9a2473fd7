"""The host: its pure decisions (`plan`) and the thin stateful wrapper (`Streamer`)."""

from .plan import HostState, host_begin, init_host
from .streamer import FrameInputs, Streamer, StreamingError, frame_inputs, replay, sweep

__all__ = ["FrameInputs", "HostState", "Streamer", "StreamingError", "frame_inputs", "host_begin", "init_host", "replay", "sweep"]
