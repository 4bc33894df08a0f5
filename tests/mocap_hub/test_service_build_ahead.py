"""The live hub's tick loop rebuilds the frames that came since the last tick in one go shortly before the next
one (HubService._build_ahead, FusionEngine.hold_builds / build_ahead), on a real hub fed by a real node."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import zmq.asyncio
from hub_fixtures import ScriptedNode, running_hub

from mocap_hub.service import BUILD_AHEAD_NS


async def test_the_frames_between_two_ticks_are_rebuilt_once_ahead_of_the_second(tmp_path: Path) -> None:
    """Between two ticks the engine holds the frames (the ingest's prepare only learns) and the loop rebuilds
    them once, before the tick: at most one rebuild ahead per tick, most of them finding the node's new frame,
    at least a few hundred microseconds before the tick and no more than BUILD_AHEAD_NS plus the loop's lag."""
    async with running_hub(tmp_path) as hub:
        engine = hub.engine
        events: list[tuple[str, int, int]] = []  # (kind, loop time ns, frames rebuilt)
        build_ahead, tick = engine.build_ahead, engine.tick
        now_ns = hub.service._now_ns

        def recorded_build_ahead() -> int:
            rebuilt = build_ahead()
            events.append(("build", now_ns(), rebuilt))
            return rebuilt

        def recorded_tick(t_ns: int) -> Any:
            events.append(("tick", now_ns(), 0))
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
    builds = [(t_ns, rebuilt, events[i + 1][1]) for i, (kind, t_ns, rebuilt) in enumerate(events[:-1])
              if kind == "build" and events[i + 1][0] == "tick"]
    assert len(builds) >= 20
    # The node's frame of the period came before the rebuild in most periods (a 4 ms window in 33 ms), and was
    # still unbuilt then: the ingest's prepare left it for the rebuild.
    assert sum(rebuilt for _, rebuilt, _ in builds) >= len(builds) // 2
    leads_ns = sorted(t_tick - t_build for t_build, _, t_tick in builds)
    assert leads_ns[len(leads_ns) // 2] > 500_000
    assert leads_ns[len(leads_ns) // 2] < BUILD_AHEAD_NS + 3_000_000
