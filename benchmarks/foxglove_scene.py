"""CPU cost of one Foxglove scene of the live view as the paths grow, with a subscribed client.

    python benchmarks/foxglove_scene.py [--vehicles 10] [--points 100,1000,5000] [--repeat 5]

Builds ``FoxgloveView``'s SceneUpdate for ``--vehicles`` believed paths of each length
(5000 is the cap per path) and logs it to a WebSocket client subscribed to every channel
(the SDK encodes only for subscribed channels), timing the view thread's CPU
(``time.thread_time``, the median of ``--repeat``). The view draws a scene at most every
0.1 s and, once a scene costs more, every 10 times its cost (at most 10 % of a core,
``service.foxglove.SCENE_CPU_SHARE``); the last key says at which period each size ends up.
Prints one JSON line ``{"scene_cpu_ms_<points>": ..., "scene_period_s_<points>": ...}``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
from collections import deque

from websockets.sync.client import connect

from robustloc.service import foxglove as fx


def subscribe_all(port: int, stop: threading.Event) -> None:
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        subs = 0
        while not stop.is_set():
            try:
                frame = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
                chans = json.loads(frame)["channels"]
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": subs + i + 1, "channelId": c["id"]} for i, c in enumerate(chans)]}))
                subs += len(chans)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--points", default="100,1000,5000")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    out = {"vehicles": args.vehicles}
    with fx.FoxgloveView(0) as view:
        stop = threading.Event()
        client = threading.Thread(target=subscribe_all, args=(view.port, stop), daemon=True)
        client.start()
        deadline = time.monotonic() + 10
        while not view.has_subscriber(fx.SCENE) and time.monotonic() < deadline:
            time.sleep(0.01)
        for n in (int(p) for p in args.points.split(",")):
            view._believed = {v: deque(((0.01 * i, 0.1 * v, 0.0) for i in range(n)), maxlen=fx.MAX_PATH)
                              for v in range(1, args.vehicles + 1)}
            times = []
            for _ in range(args.repeat):
                t0 = time.thread_time()
                view._log_scene(time.time())
                times.append(time.thread_time() - t0)
            cpu = statistics.median(times)
            out[f"scene_cpu_ms_{n}"] = round(1e3 * cpu, 2)
            out[f"scene_period_s_{n}"] = round(max(fx.SCENE_PERIOD, cpu / fx.SCENE_CPU_SHARE), 3)
        stop.set()
        client.join(5)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
