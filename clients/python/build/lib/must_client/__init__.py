"""Client of `must serve`: a trained MuST policy behind a socket.

Each request is one msgpack map in one websocket binary message, and so is each reply
(protocol version 1; the reference is docs/serve.md in the must repository). A refusal
raises `ServerError`, whose `field` names what was wrong (`pick.height`, `tool.rot`, ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Union

import msgpack
import numpy as np
from websockets.sync.client import connect, unix_connect

__all__ = ["Client", "Session", "Decision", "ServerError", "VERSION", "HEIGHT", "WIDTH"]

VERSION = 1
HEIGHT, WIDTH = 48, 60
MAX_MESSAGE = 1 << 20

Image = Union[np.ndarray, dict]


class ServerError(Exception):
    """The server refused a request: `field` names what, `message` says why."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass
class Decision:
    """One inference: ρ per skill, ProGSS's choice, and the chunk in world coordinates."""

    session: int
    step: int
    progress: np.ndarray  # float32 (skills,)
    skill: Optional[str]  # None once every skill is done
    segment: Optional[str]
    head: Optional[str]
    pos: np.ndarray  # float32 (H, 3): target positions, metres
    rot: np.ndarray  # float32 (H, 4): target orientations, quaternions x, y, z, w
    suction: np.ndarray  # int8 (H,): 1 on, -1 off, 0 hold
    forward_us: int
    server_us: int


def _image(img: Image, name: str) -> dict:
    """An image as the protocol carries it."""
    if isinstance(img, dict):
        mask = np.ascontiguousarray(img["mask"], dtype=np.uint8)
        if "depth" in img:
            depth = np.ascontiguousarray(img["depth"], dtype="<f4")
            return {"depth": depth.tobytes(), "mask": mask.tobytes()}
        height = np.ascontiguousarray(img["height"], dtype=np.uint8)
        return {"height": height.tobytes(), "mask": mask.tobytes()}
    arr = np.ascontiguousarray(img, dtype=np.uint8)
    if arr.shape != (2, HEIGHT, WIDTH):
        raise ValueError(f"{name}: shape {arr.shape}, expected (2, {HEIGHT}, {WIDTH}) (height, mask)")
    return {"height": arr[0].tobytes(), "mask": arr[1].tobytes()}


def _floats(v, n: int, name: str) -> list:
    out = [float(x) for x in np.asarray(v, dtype=np.float64).reshape(-1)]
    if len(out) != n:
        raise ValueError(f"{name}: {len(out)} numbers, expected {n}")
    return out


class Client:
    """One connection to a server: `HOST:PORT` or `unix:PATH`."""

    def __init__(self, address: str, timeout: Optional[float] = 30.0):
        if address.startswith("unix:"):
            self._ws = unix_connect(
                address[len("unix:"):], uri="ws://localhost/", max_size=MAX_MESSAGE,
                compression=None, open_timeout=timeout,
            )
        else:
            self._ws = connect(
                f"ws://{address}/", max_size=MAX_MESSAGE, compression=None, open_timeout=timeout,
            )
        self._timeout = timeout
        self._next_id = 1

    def call(self, request: dict) -> dict:
        """Send one request (a dict; `v` and `id` are added) and return its reply."""
        request = {"v": VERSION, **request, "id": self._next_id}
        self._next_id += 1
        self._ws.send(msgpack.packb(request, use_bin_type=True))
        reply = msgpack.unpackb(self._ws.recv(timeout=self._timeout), raw=False)
        if reply.get("type") == "error":
            raise ServerError(reply["field"], reply["message"])
        if reply.get("id") != request["id"]:
            raise RuntimeError(f"the server answered request {reply.get('id')}, not {request['id']}")
        return reply

    def hello(self) -> dict:
        """What the server runs: model, skills, image shape, closed-loop settings."""
        return self.call({"type": "hello"})

    def open(
        self,
        sequence: Sequence[str],
        *,
        corner: Optional[str] = None,
        instruction: Optional[str] = None,
        goal_image: Optional[np.ndarray] = None,
    ) -> "Session":
        """A session for a task: its skills in order and one goal (a corner such as
        `top-left`, an instruction, or a goal image of shape (2, 48, 60))."""
        goals = [g for g in (corner, instruction, goal_image) if g is not None]
        if len(goals) != 1:
            raise ValueError("give exactly one of corner, instruction and goal_image")
        if corner is not None:
            goal = {"corner": corner}
        elif instruction is not None:
            goal = {"instruction": instruction}
        else:
            goal = {"image": _image(goal_image, "goal_image")}
        reply = self.call({"type": "open", "sequence": list(sequence), "goal": goal})
        return Session(self, reply)

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Session:
    """A task's session: the server keeps its ProGSS state between inferences."""

    def __init__(self, client: Client, opened: dict):
        self._client = client
        self.id: int = opened["session"]
        self.sequence: list = opened["sequence"]
        self.thresholds = np.asarray(opened["thresholds"], dtype=np.float32)
        self.margins = np.asarray(opened["margins"], dtype=np.float32)

    def infer(
        self,
        pick: Image,
        pack: Image,
        tool_pos,
        tool_rot,
        suction_on: bool,
        attached: bool,
        step: Optional[int] = None,
    ) -> Decision:
        """ρ, ProGSS's choice and the next chunk for one look. `pick` and `pack` are each
        a uint8 array (2, 48, 60) of height and class mask, or a dict with `depth` (float32
        metres from the camera, (48, 60)) and `mask`."""
        request = {
            "type": "infer",
            "session": self.id,
            "pick": _image(pick, "pick"),
            "pack": _image(pack, "pack"),
            "tool": {
                "pos": _floats(tool_pos, 3, "tool_pos"),
                "rot": _floats(tool_rot, 4, "tool_rot"),
                "suction_on": bool(suction_on),
                "attached": bool(attached),
            },
        }
        if step is not None:
            request["step"] = int(step)
        r = self._client.call(request)
        chunk = r["chunk"]
        n = chunk["len"]
        return Decision(
            session=r["session"],
            step=r["step"],
            progress=np.asarray(r["progress"], dtype=np.float32),
            skill=r.get("skill"),
            segment=r.get("segment"),
            head=r.get("head"),
            pos=np.frombuffer(chunk["pos"], dtype="<f4").reshape(n, 3),
            rot=np.frombuffer(chunk["rot"], dtype="<f4").reshape(n, 4),
            suction=np.frombuffer(chunk["suction"], dtype=np.int8),
            forward_us=r["timing"]["forward_us"],
            server_us=r["timing"]["server_us"],
        )

    def close(self) -> None:
        self._client.call({"type": "close", "session": self.id})
