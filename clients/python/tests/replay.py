"""Replay a `must serve --record` transcript through the Python client against a server of
the same model, and check every reply: ρ, the choice, the head and the whole chunk, bit for
bit. Exit status 0 when all agree.

    python clients/python/tests/replay.py --server unix:/tmp/must.sock --transcript rec.msgpack
"""

import argparse
import os
import sys

import msgpack
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from must_client import HEIGHT, WIDTH, Client, ServerError  # noqa: E402


def image(m: dict):
    if "depth" in m:
        return {
            "depth": np.frombuffer(m["depth"], dtype="<f4").reshape(HEIGHT, WIDTH),
            "mask": np.frombuffer(m["mask"], dtype=np.uint8).reshape(HEIGHT, WIDTH),
        }
    return np.stack(
        [np.frombuffer(m[k], dtype=np.uint8).reshape(HEIGHT, WIDTH) for k in ("height", "mask")]
    )


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True)
    ap.add_argument("--transcript", required=True)
    args = ap.parse_args()
    client = Client(args.server)
    sessions = {}
    checked = 0
    with open(args.transcript, "rb") as f:
        for request, reply in msgpack.Unpacker(f, raw=False):
            req = msgpack.unpackb(request, raw=False)
            rep = msgpack.unpackb(reply, raw=False)
            kind = req.get("type")
            if rep["type"] == "error" or kind == "hello":
                continue
            if kind == "open":
                goal = req["goal"]
                s = client.open(
                    req["sequence"],
                    corner=goal.get("corner"),
                    instruction=goal.get("instruction"),
                    goal_image=image(goal["image"]) if "image" in goal else None,
                )
                sessions[rep["session"]] = s
                assert list(s.thresholds) == list(np.float32(rep["thresholds"])), "thresholds"
            elif kind == "close":
                sessions.pop(req["session"]).close()
            elif kind == "infer":
                t = req["tool"]
                d = sessions[req["session"]].infer(
                    image(req["pick"]), image(req["pack"]), t["pos"], t["rot"],
                    t["suction_on"], t["attached"], step=req.get("step"),
                )
                want = rep["chunk"]
                same = (
                    np.array_equal(d.progress, np.asarray(rep["progress"], dtype=np.float32))
                    and d.skill == rep.get("skill")
                    and d.segment == rep.get("segment")
                    and d.head == rep.get("head")
                    and d.pos.tobytes() == want["pos"]
                    and d.rot.tobytes() == want["rot"]
                    and d.suction.tobytes() == want["suction"]
                )
                if not same:
                    print(f"inference {checked} (step {req.get('step')}) differs:", d, rep, file=sys.stderr)
                    return 1
                checked += 1
    try:
        sessions_left = len(sessions)
        client.call({"type": "close", "session": 2**62})
    except ServerError as e:
        assert e.field == "session", e.field
    print(f"replayed {checked} inferences of the transcript; every reply agrees ({sessions_left} sessions left open)")
    return 0 if checked > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
