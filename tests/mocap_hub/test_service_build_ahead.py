"""The live hub's tick loop rebuilds the frames that came since the last tick in one go shortly before the next
one (HubService._build_ahead, FusionEngine.hold_builds / build_ahead), on a real hub fed by a real node."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import zmq.asyncio
from hub_fixtures import ScriptedNode, running_hub


async def test_the_frames_between_two_ticks_are_rebuilt_once_ahead_of_the_second(tmp_path: Path) -> None:
    """Between two ticks the engine holds the frames (the ingest's prepare only learns) and the loop rebuilds
    them once, before the tick: at most one rebuild ahead per tick, each while the tick loop still waits for
    its tick, most of them finding the node's new frame."""
    async with running_hub(tmp_path) as hub:
        engine = hub.engine
        events: list[tuple[str, bool, int]] = []  # (kind, the tick loop waiting for its tick, frames rebuilt)
        build_ahead, tick = engine.build_ahead, engine.tick
        service = hub.service

        def recorded_build_ahead() -> int:
            rebuilt = build_ahead()
            events.append(("build", service._tick_sleep is not None, rebuilt))
            return rebuilt

        def recorded_tick(t_ns: int) -> Any:
            events.append(("tick", service._tick_sleep is not None, 0))
            return tick(t_ns)

        engine.build_ahead = recorded_build_ahead  # type: ignore[method-assign]
        engine.tick = recorded_tick  # type: ignore[method-assign,assignment]
        ctx = zmq.asyncio.Context()
        node = ScriptedNode(ctx, hub.zmq_endpoint, "k1")
        try:
            await node.join()
            async with node.streaming():
                await hub.until(lambda: hub.frames() >= 30 and sum(e[0] == "tick" for e in events) >= 30)
        finally:
            node.close()
            ctx.destroy(linger=0)
        assert hub.service.tick_errors == 0
    kinds = "".join(kind[0] for kind, _, _ in events)
    assert "bb" not in kinds  # one rebuild ahead a tick at most
    builds = [(waiting, rebuilt) for i, (kind, waiting, rebuilt) in enumerate(events[:-1])
              if kind == "build" and events[i + 1][0] == "tick"]
    assert len(builds) >= 20
    assert all(waiting for waiting, _ in builds)  # ahead of the tick, not in it
    # The node's frame of the period came before the rebuild in most periods (a 4 ms window in 33 ms), and was
    # still unbuilt then: the ingest's prepare left it for the rebuild.
    assert sum(rebuilt for _, rebuilt in builds) >= len(builds) // 2
