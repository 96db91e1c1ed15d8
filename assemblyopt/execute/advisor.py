"""Alignment advisors: after a failed try, look at the wrist camera's key frames and say
which way the held part should move, as the method's vision feedback does (App. F).

The contract (the method's): one of ``up``, ``down``, ``left``, ``right`` (a 2 mm move
of the held part in the camera's image plane) or ``hold``, with a reason, as JSON
``{"action": ..., "reason": ...}``. Every advisor answers an :class:`Advice`; an answer
off the contract is rejected with a message and counts as ``hold``.

- :class:`OracleAdvisor`: reads the true misalignment from the simulation (the bound
  no camera can beat);
- :class:`ImageAdvisor`: no learned weights. It renders what the robot expects to see
  (its model of the scene: the held part at the planned grasp, the assembled parts at
  their planned poses, the arm where it is) and compares it with what the camera saw:
  each part is segmented by its colour, the held part's shift between the two images is
  how far it sits off in the hand, the mating parts' shift how far the assembly is off;
  their difference is the move that aligns them. A shift is found by registering the
  two images' silhouettes (only where a region is seen against something behind it:
  its outline against the fingers or the image border does not move with it), scaled
  to metres by the depth image, with the depth change along the optical axis; the
  median over the key frames.
- :class:`HttpAdvisor`: a client of an OpenAI-compatible chat endpoint (a vision
  language model): the frames as PNG images and the method's prompt; the JSON answer
  parsed and checked.
"""

from __future__ import annotations

import base64
import io
import json
import re
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from assemblyopt.errors import ConfigError
from assemblyopt.execute.backend import CameraImage

ACTIONS: tuple[str, ...] = ("up", "down", "left", "right", "hold")
#: the four moves as camera-frame unit vectors (image up is the camera's +y)
_MOVES: dict[str, NDArray[np.float64]] = {
    "up": np.array([0.0, 1.0, 0.0]),
    "down": np.array([0.0, -1.0, 0.0]),
    "left": np.array([-1.0, 0.0, 0.0]),
    "right": np.array([1.0, 0.0, 0.0]),
}

PROMPT = (
    "You are looking at frames from a camera on a robot's wrist. The robot holds a part "
    "and tried to insert it into (or onto) the parts already assembled, and the try "
    "failed. Judge where the held part is relative to where it has to go, in the image. "
    'Answer with JSON only: {"action": A, "reason": R}, A one of "up", "down", "left", '
    '"right" (move the held part 2 mm that way in the image) or "hold" (it is aligned), '
    "R one short sentence."
)


@dataclass(frozen=True)
class Advice:
    action: str
    reason: str
    #: False: the answer was off the contract (then the action is "hold")
    valid: bool = True
    advisor: str = ""


@dataclass
class AdviceContext:
    """What an advisor may look at after a failed try: the key frames, what the robot
    expected to see in each (its model's rendering; for the image advisor), the
    insertion direction (world), and in simulation the true misalignment: the world
    vector (m) the TCP's goal is off the planned one (for the oracle)."""

    frames: list[CameraImage]
    path_direction: NDArray[np.float64]
    expected: list[CameraImage] = field(default_factory=list)
    held_colour: tuple[float, float, float] | None = None
    mating_colours: list[tuple[float, float, float]] = field(default_factory=list)
    true_offset_m: NDArray[np.float64] | None = None


class Advisor(Protocol):
    name: str

    def advise(self, context: AdviceContext) -> Advice: ...


def lateral_moves(
    R_world_camera: NDArray, path_direction: NDArray
) -> dict[str, NDArray[np.float64]]:
    """Each move as a world unit vector across the path (its component along the path
    removed: a move along the insertion line would not align anything); a move whose
    direction is nearly along the path is left out."""
    p = np.asarray(path_direction, float)
    p = p / np.linalg.norm(p)
    out = {}
    for name, d in _MOVES.items():
        w = np.asarray(R_world_camera, float) @ d
        lat = w - (w @ p) * p
        n = float(np.linalg.norm(lat))
        if n > 0.3:
            out[name] = lat / n
    return out


def advice_for_offset(
    offset_m: NDArray,
    R_world_camera: NDArray,
    path_direction: NDArray,
    hold_m: float,
    advisor: str,
) -> Advice:
    """The move that best reduces a world misalignment ``offset_m`` (where the TCP has to
    go minus where it is headed), or ``hold`` when its part across the path is under
    ``hold_m``."""
    p = np.asarray(path_direction, float)
    p = p / np.linalg.norm(p)
    e = np.asarray(offset_m, float)
    lat = e - (e @ p) * p
    if np.linalg.norm(lat) < hold_m:
        return Advice(
            "hold", f"aligned within {1000 * hold_m:.1f} mm across the path", True, advisor
        )
    moves = lateral_moves(R_world_camera, path_direction)
    name = max(moves, key=lambda k: float(moves[k] @ lat))
    return Advice(
        name,
        f"the part is {1000 * float(np.linalg.norm(lat)):.1f} mm off its goal across the path",
        True,
        advisor,
    )


def _key_frames(frames: list[CameraImage], n: int = 10) -> list[CameraImage]:
    if len(frames) <= n:
        return list(frames)
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    return [frames[i] for i in idx]


@dataclass
class OracleAdvisor:
    """The true misalignment (simulation only) as advice, in the last frame's camera."""

    hold_m: float = 0.001
    name: str = "oracle"

    def advise(self, context: AdviceContext) -> Advice:
        if context.true_offset_m is None or not context.frames:
            return Advice("hold", "no ground truth here (the oracle needs the simulation)", False)
        R = context.frames[-1].T_world_camera[:3, :3]
        return advice_for_offset(
            context.true_offset_m, R, context.path_direction, self.hold_m, self.name
        )


def segment_colour(
    rgb: NDArray, colour: tuple[float, float, float], tol: float = 0.06, min_spread: int = 30
) -> NDArray[np.bool_]:
    """Pixels of a saturated ``colour`` (RGB in [0, 1]): chromaticity ``rgb / sum``
    within ``tol`` of the colour's, and saturated (max − min channel ≥ ``min_spread``
    of 255); shading changes brightness, not chromaticity."""
    x = rgb.astype(np.float64)
    s = x.sum(axis=-1, keepdims=True)
    chroma = x / np.maximum(s, 1.0)
    c = np.asarray(colour, float)
    c = c / c.sum()
    close = np.linalg.norm(chroma - c, axis=-1) < tol
    return close & ((x.max(axis=-1) - x.min(axis=-1)) >= min_spread)


def silhouette_edges(
    mask: NDArray[np.bool_], depth: NDArray, step_m: float = 0.002
) -> NDArray[np.bool_]:
    """The pixels of ``mask``'s outline where it is seen against something behind it
    (a neighbour outside the mask farther away by ``step_m``, none nearer): where the
    region really ends. Its outline against something in front of it (the fingers that
    hold it, the part held over it) and the image's border are left out: they stay put
    when the region moves."""
    h, w = mask.shape
    behind = np.zeros_like(mask)
    front = np.zeros_like(mask)
    for dv, du in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        nb_in = np.zeros_like(mask)
        nb_depth = np.zeros_like(depth)
        src = (slice(max(dv, 0), h + min(dv, 0)), slice(max(du, 0), w + min(du, 0)))
        dst = (slice(max(-dv, 0), h + min(-dv, 0)), slice(max(-du, 0), w + min(-du, 0)))
        nb_in[dst] = True  # the neighbour is in the image
        nb_depth[dst] = depth[src]
        nb_mask = np.zeros_like(mask)
        nb_mask[dst] = mask[src]
        out = nb_in & ~nb_mask
        behind |= out & (nb_depth > depth + step_m)
        front |= out & (nb_depth < depth - step_m)
    return mask & behind & ~front


def _blur(x: NDArray, sigma_px: float = 1.5) -> NDArray[np.float64]:
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(x.astype(np.float64), sigma_px)


def register_shift(a: NDArray, b: NDArray, max_px: int = 24) -> tuple[NDArray, float] | None:
    """The image shift (du, dv) pixels that carries map ``b`` onto map ``a`` (cross-
    correlation of the blurred maps, sub-pixel by a parabola at the peak), and the
    peak's height; None if either map is empty."""
    if a.sum() < 8 or b.sum() < 8:
        return None
    A, B = _blur(a), _blur(b)
    h, w = A.shape
    Fa = np.fft.rfft2(A, s=(2 * h, 2 * w))
    Fb = np.fft.rfft2(B, s=(2 * h, 2 * w))
    corr = np.fft.irfft2(Fa * np.conj(Fb), s=(2 * h, 2 * w))
    corr = np.roll(np.roll(corr, max_px, axis=0), max_px, axis=1)[
        : 2 * max_px + 1, : 2 * max_px + 1
    ]
    iv, iu = np.unravel_index(int(np.argmax(corr)), corr.shape)

    def refine(c_m: float, c_0: float, c_p: float) -> float:
        d = c_m - 2 * c_0 + c_p
        return 0.0 if d >= 0 else 0.5 * (c_m - c_p) / d

    du = dv = 0.0
    if 0 < iu < corr.shape[1] - 1:
        du = refine(corr[iv, iu - 1], corr[iv, iu], corr[iv, iu + 1])
    if 0 < iv < corr.shape[0] - 1:
        dv = refine(corr[iv - 1, iu], corr[iv, iu], corr[iv + 1, iu])
    return np.array([iu - max_px + du, iv - max_px + dv]), float(corr[iv, iu])


def region_shift_m(
    obs: CameraImage, exp: CameraImage, m_obs: NDArray, m_exp: NDArray
) -> NDArray[np.float64] | None:
    """How far a segmented region moved from the expected image to the observed one, in
    the camera frame (m): its silhouettes' image shift (:func:`register_shift`) scaled by
    depth / focal length, and its depth change along the optical axis at the pixels it
    covers in both images once shifted back. (A point-to-line perspective refinement of
    the shift was tried: 36 of 48 test frames agreed with the oracle, against 46 for
    this.)"""
    e_obs = silhouette_edges(m_obs, obs.depth_m)
    e_exp = silhouette_edges(m_exp, exp.depth_m)
    reg = register_shift(e_obs, e_exp)
    if reg is None:
        return None
    du, dv = reg[0]
    z = float(np.median(obs.depth_m[m_obs]))
    # the depth change where the region overlaps itself once shifted back: the same
    # surface points (a median of whole regions would change with the crop)
    iu, iv = round(du), round(dv)
    h, w = m_obs.shape
    so = (slice(max(iv, 0), h + min(iv, 0)), slice(max(iu, 0), w + min(iu, 0)))
    se = (slice(max(-iv, 0), h + min(-iv, 0)), slice(max(-iu, 0), w + min(-iu, 0)))
    both = m_obs[so] & m_exp[se]
    if both.sum() < 8:
        return None
    dz = float(np.median(obs.depth_m[so][both] - exp.depth_m[se][both]))
    f = float(obs.K[0, 0])
    return np.array([du * z / f, -dv * z / f, -dz])  # MuJoCo's camera: y up, looks along −z


@dataclass
class ImageAdvisor:
    """Render-and-compare by colour and depth (see the module docstring)."""

    hold_m: float = 0.001
    name: str = "image"

    def estimate(self, context: AdviceContext) -> NDArray[np.float64] | None:
        """The world move (m) that aligns the held part with its goal, or None when the
        frames do not show the parts."""
        if context.held_colour is None or not context.expected:
            return None
        moves = []
        frames = _key_frames(context.frames)
        expected = _key_frames(context.expected)
        for obs, exp in zip(frames, expected, strict=True):
            h_obs = segment_colour(obs.rgb, context.held_colour)
            h_exp = segment_colour(exp.rgb, context.held_colour)
            held = region_shift_m(obs, exp, h_obs, h_exp)
            if held is None:
                continue
            m_obs = np.zeros(h_obs.shape, bool)
            m_exp = np.zeros(h_obs.shape, bool)
            for c in context.mating_colours:
                m_obs |= segment_colour(obs.rgb, c)
                m_exp |= segment_colour(exp.rgb, c)
            mate = region_shift_m(obs, exp, m_obs, m_exp)
            if mate is None:
                mate = np.zeros(3)
            moves.append(obs.T_world_camera[:3, :3] @ (mate - held))
        if not moves:
            return None
        return np.median(np.array(moves), axis=0)

    def advise(self, context: AdviceContext) -> Advice:
        move = self.estimate(context)
        if move is None:
            return Advice("hold", "the held part is not in view", False, self.name)
        R = context.frames[-1].T_world_camera[:3, :3]
        return advice_for_offset(move, R, context.path_direction, self.hold_m, self.name)


_JSON = re.compile(r"\{.*\}", re.DOTALL)


def parse_advice(text: str, advisor: str = "http") -> Advice:
    """An answer in the contract, or a rejected one (``hold``, ``valid`` False) that says
    what was wrong with it."""
    m = _JSON.search(text or "")
    if m is None:
        return Advice(
            "hold", f"rejected: no JSON object in the answer {text[:80]!r}", False, advisor
        )
    try:
        obj = json.loads(m.group(0))
    except json.JSONDecodeError as err:
        return Advice("hold", f"rejected: malformed JSON ({err.msg})", False, advisor)
    if not isinstance(obj, dict):
        return Advice("hold", "rejected: the answer is not a JSON object", False, advisor)
    action = obj.get("action")
    if not isinstance(action, str) or action.strip().lower() not in ACTIONS:
        return Advice(
            "hold",
            f"rejected: action {action!r} is not one of {', '.join(ACTIONS)}",
            False,
            advisor,
        )
    reason = obj.get("reason", "")
    if not isinstance(reason, str):
        return Advice("hold", "rejected: the reason is not a string", False, advisor)
    return Advice(action.strip().lower(), reason.strip(), True, advisor)


def _png_data_url(rgb: NDArray[np.uint8]) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(rgb, np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


@dataclass
class HttpAdvisor:
    """A vision-language model behind an OpenAI-compatible chat completions endpoint.
    ``url``: the server (``/v1/chat/completions`` is added unless the URL ends in
    ``/chat/completions``); ``api_key``: sent as a bearer token if given."""

    url: str
    model: str = "gpt-4o"
    timeout_s: float = 30.0
    api_key: str | None = None
    name: str = "http"

    def __post_init__(self) -> None:
        if not self.url.startswith(("http://", "https://")):
            raise ConfigError(
                f"advisor URL {self.url!r} is not an http(s) URL.",
                "Give it as http:URL, e.g. http:http://localhost:8000.",
            )

    @property
    def endpoint(self) -> str:
        u = self.url.rstrip("/")
        return u if u.endswith("/chat/completions") else u + "/v1/chat/completions"

    def request_body(self, context: AdviceContext) -> dict:
        content: list[dict] = [{"type": "text", "text": PROMPT}]
        for f in _key_frames(context.frames):
            content.append({"type": "image_url", "image_url": {"url": _png_data_url(f.rgb)}})
        return {
            "model": self.model,
            "messages": [{"role": "user", "content": content}],
            "temperature": 0,
        }

    def advise(self, context: AdviceContext) -> Advice:
        body = json.dumps(self.request_body(context)).encode()
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        req = urllib.request.Request(self.endpoint, body, headers, method="POST")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                reply = json.loads(resp.read().decode("utf-8"))
        except TimeoutError:
            return Advice(
                "hold", f"rejected: no answer within {self.timeout_s:g} s", False, self.name
            )
        except urllib.error.HTTPError as err:
            return Advice(
                "hold", f"rejected: the endpoint answered HTTP {err.code}", False, self.name
            )
        except (urllib.error.URLError, OSError) as err:
            reason = getattr(err, "reason", err)
            if isinstance(reason, TimeoutError):
                return Advice(
                    "hold", f"rejected: no answer within {self.timeout_s:g} s", False, self.name
                )
            return Advice(
                "hold", f"rejected: cannot reach the endpoint ({reason})", False, self.name
            )
        except json.JSONDecodeError:
            return Advice("hold", "rejected: the endpoint's reply is not JSON", False, self.name)
        try:
            text = reply["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            return Advice(
                "hold", "rejected: the reply has no choices[0].message.content", False, self.name
            )
        if isinstance(text, list):  # content parts
            text = " ".join(p.get("text", "") for p in text if isinstance(p, dict))
        return parse_advice(str(text), self.name)


def make_advisor(spec: str) -> Advisor | None:
    """``none``, ``oracle``, ``image`` or ``http:URL`` (model from the URL's ``#model``
    fragment, default gpt-4o; key from the environment's OPENAI_API_KEY)."""
    import os

    if spec in ("none", ""):
        return None
    if spec == "oracle":
        return OracleAdvisor()
    if spec == "image":
        return ImageAdvisor()
    if spec.startswith("http:"):
        url = spec[len("http:") :]
        url, _, model = url.partition("#")
        return HttpAdvisor(url, model or "gpt-4o", api_key=os.environ.get("OPENAI_API_KEY"))
    raise ConfigError(f"unknown advisor {spec!r}.", "Use one of none, oracle, image, http:URL.")
