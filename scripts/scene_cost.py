"""What the 3D view's drawing thread costs for N Viser clients (each its own session).

    .venv/bin/python scripts/scene_cost.py [--clients 1 10 40] [--mode ampc|race] [--frames 60]

Starts a guarded SceneServer on loopback, opens N WebSocket clients that speak viser's
protocol (subprotocol, a camera message; they read and drop what they get), binds each to
a session of its own, then per frame steps every session once (not timed: the arms move
every frame, the worst case) and times ``draw_once`` (wall and the drawing thread's CPU
time). Also reported: a frame when nothing moved, the CPU time viser's event-loop thread
spent serialising and sending (per frame),
and the bytes each client received per frame.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import threading
import time

import msgspec
import viser
from mpclab.app.scene import UPDATE_HZ, SceneServer
from mpclab.app.sessions import SessionManager
from viser import _messages as vm
from websockets.asyncio.client import connect

CAMERA = vm.ViewerCameraMessage(
    wxyz=(1.0, 0.0, 0.0, 0.0),
    position=(0.35, -1.45, 0.45),
    fov=0.87,
    near=0.01,
    far=100.0,
    image_height=480,
    image_width=640,
    look_at=(0.35, 0.0, 0.35),
    up_direction=(0.0, 0.0, 1.0),
)


class Clients:
    """N reading clients on one asyncio loop of their own (one thread)."""

    def __init__(self, urls: list[str]):
        self.received = 0  # bytes
        self.loop = asyncio.new_event_loop()
        self._stop = asyncio.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(urls,), daemon=True)
        self._thread.start()
        self._ready.wait(30)

    def _run(self, urls) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self._main(urls))

    async def _main(self, urls) -> None:
        self._stop = asyncio.Event()
        sockets = [
            await connect(u, subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
            for u in urls
        ]
        camera = msgspec.msgpack.encode(CAMERA.as_serializable_dict())
        for ws in sockets:
            await ws.send(camera)
        readers = [asyncio.create_task(self._read(ws)) for ws in sockets]
        self._ready.set()
        await self._stop.wait()
        for ws in sockets:
            await ws.close()
        await asyncio.gather(*readers, return_exceptions=True)

    async def _read(self, ws) -> None:
        async for data in ws:
            self.received += len(data)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


def thread_cpu_s(thread: threading.Thread) -> float:
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def measure(n: int, mode: str, frames: int) -> dict:
    manager = SessionManager(max_sessions=n + 1, max_per_client=n + 1)
    sessions = [manager.create(owner="bench", mode=mode) for _ in range(n)]
    scene = SceneServer(manager, "127.0.0.1", 0, allowed_page_origins=set(), autostart=False)
    clients = Clients([f"ws://127.0.0.1:{scene.port}/?session={s.id}" for s in sessions])
    try:
        deadline = time.monotonic() + 30
        while len(scene.bindings()) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        scene.draw_once()  # bind and build every scene
        loop_thread = scene.server._websock_server._server_thread
        time.sleep(0.5)
        moving, moving_cpu, still = [], [], []
        cpu0, bytes0 = thread_cpu_s(loop_thread), clients.received
        for _ in range(frames):
            for s in sessions:
                s.step()
            t0, c0 = time.perf_counter(), time.thread_time()
            scene.draw_once()
            moving.append(time.perf_counter() - t0)
            moving_cpu.append(time.thread_time() - c0)
            time.sleep(1.0 / UPDATE_HZ)
        time.sleep(0.3)  # let the loop send the last frames
        loop_ms = (thread_cpu_s(loop_thread) - cpu0) / frames * 1e3
        kb = (clients.received - bytes0) / frames / n / 1024
        for _ in range(frames):
            t0 = time.perf_counter()
            scene.draw_once()
            still.append(time.perf_counter() - t0)
        return {
            "clients": n,
            "mode": mode,
            "moving_ms": statistics.mean(moving) * 1e3,
            "moving_p95_ms": sorted(moving)[int(0.95 * (frames - 1))] * 1e3,
            "moving_cpu_ms": statistics.mean(moving_cpu) * 1e3,
            "still_ms": statistics.mean(still) * 1e3,
            "loop_ms": loop_ms,
            "kb_per_client_frame": kb,
        }
    finally:
        clients.close()
        scene.stop()
        manager.stop()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, nargs="+", default=[1, 10, 40])
    p.add_argument("--mode", default="ampc", choices=["ampc", "lmpc", "nmpc", "race"])
    p.add_argument("--frames", type=int, default=60)
    a = p.parse_args()
    print(
        f"{'clients':>7} {'mode':>5} {'draw ms':>8} {'p95 ms':>7} {'cpu ms':>7} {'still ms':>8} "
        f"{'loop ms':>8} {'kB/client/frame':>16}   (per frame; one frame every "
        f"{1e3 / UPDATE_HZ:.0f} ms)"
    )
    for n in a.clients:
        r = measure(n, a.mode, a.frames)
        print(
            f"{r['clients']:>7} {r['mode']:>5} {r['moving_ms']:>8.2f} {r['moving_p95_ms']:>7.2f} "
            f"{r['moving_cpu_ms']:>7.2f} "
            f"{r['still_ms']:>8.2f} {r['loop_ms']:>8.2f} {r['kb_per_client_frame']:>16.2f}"
        )


if __name__ == "__main__":
    main()
