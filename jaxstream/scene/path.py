"""Camera paths in the sample's text format, and their playback (SPEC 4).

The format (vk_lod_clusters `docs/camera_paths.md`):

    smooth 1 loop 0 dur 10 ;                    # optional header, words in any order
      {0, 2, 5}, {0, 0, 0}, {0, 1, 0}, {60} ;   # {eye}, {center}, {up}, {fov in degrees}
      {5, 2, 0}, {0, 0, 0}, {0, 1, 0}         # the fov is optional

Keyframes are separated by `;`; `#` starts a comment that runs to the end of the line; spaces
and newlines are free. A file may hold several paths, each starting with its header (the
sample starts each with `smooth`); `CameraPath.parse_all` reads them all. We also accept a
bare fov number (`..., 60`) and a header without the `;` after it; `to_text` writes the
canonical form above.

Playback: the position t in [0, 1] is spread evenly over the segments between keys (each
segment gets the same share of t, as the sample's fixed-frame playback does), and fixed-frame
playback maps frame f of N to t = f / (N - 1). Smooth paths use uniform Catmull-Rom splines
(tension 1/2) through eye, center, up and fov; otherwise interpolation is piecewise linear.
An open Catmull-Rom path repeats its end keys as the missing outer neighbours. With loop on,
the path closes with a segment from the last key back to the first (and Catmull-Rom
neighbours wrap around), so t = 1 is t = 0 again; when the last key already equals the first
(the sample's way of authoring a loop) that key is the join, not an extra zero-length segment.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera

__all__ = ["CameraPath", "CameraPathError", "Keyframe"]

_HEADER_WORDS = ("smooth", "loop", "dur")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_NON_FINITE = re.compile(r"[+-]?(?:inf|infinity|nan)", re.IGNORECASE)
# Positions this close to a key (relative to the segment length) are the key itself, so
# playback hits keyframes exactly despite rounding in f / (N - 1) * segments.
_KEY_SNAP = 1e-9


class CameraPathError(ValueError):
    """A malformed camera path. `line` and `column` (1-based) point at the problem; both are
    None for problems of the whole file (missing file, index out of range)."""

    def __init__(self, message: str, line: int | None = None, column: int | None = None, source: str | None = None):
        self.message, self.line, self.column, self.source = message, line, column, source
        where = f"line {line}, column {column}" if line is not None else ""
        if source and where:
            where = f"{source}: {where}"
        elif source:
            where = source
        super().__init__(f"{where}: {message}" if where else message)


def _vec3(name: str, value) -> tuple[float, float, float]:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (3,):
        raise ValueError(f"{name} must be 3 numbers, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    return (float(array[0]), float(array[1]), float(array[2]))


def _check_fov(name: str, fov) -> float:
    fov = float(fov)
    if not (math.isfinite(fov) and 0.0 < fov < 180.0):
        raise ValueError(f"{name} must lie in (0, 180) degrees, got {fov!r}")
    return fov


@dataclass(frozen=True)
class Keyframe:
    """One key of a camera path: eye, center (the look-at point), up, and the vertical fov in
    degrees (None: the path's `default_fov`). Validated like a `Camera`."""

    eye: tuple[float, float, float]
    center: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "eye", _vec3("eye", self.eye))
        object.__setattr__(self, "center", _vec3("center", self.center))
        object.__setattr__(self, "up", _vec3("up", self.up))
        if self.fov is not None:
            object.__setattr__(self, "fov", _check_fov("fov", self.fov))
        # Same rules as a camera: eye != center, up not parallel to the view.
        try:
            Camera(self.eye, self.center, self.up, self.fov if self.fov is not None else 45.0)
        except ValueError as error:
            message = str(error).removeprefix("Camera: ").replace("target", "center")
            raise ValueError(f"Keyframe: {message}") from None

    def to_text(self) -> str:
        vec = lambda v: "{" + ", ".join(_fmt(x) for x in v) + "}"  # noqa: E731
        text = f"{vec(self.eye)}, {vec(self.center)}, {vec(self.up)}"
        return text if self.fov is None else text + ", {" + _fmt(self.fov) + "}"


def _fmt(x: float) -> str:
    """Shortest text that reads back to the same float64."""
    x = float(x)
    if x == int(x) and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


# ============================================================================ playback


@dataclass(frozen=True)
class CameraPath:
    """A keyframed camera path (immutable).

    Attributes:
      keyframes    tuple[Keyframe]  at least one; a single key is a still camera
      smooth       bool             Catmull-Rom (True) or piecewise linear (False)
      loop         bool             close the path: t = 1 comes back to the first key
      duration     float            seconds for real-time playback (`camera_at_time`); the
                                    fixed-frame playback of `cameras` ignores it
      default_fov  float            degrees, for keyframes that give no fov
    """

    keyframes: tuple[Keyframe, ...]
    smooth: bool = False
    loop: bool = False
    duration: float = 10.0
    default_fov: float = 45.0
    _controls: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        keys = tuple(self.keyframes)
        if not keys:
            raise ValueError("CameraPath: a path needs at least one keyframe")
        for i, key in enumerate(keys):
            if not isinstance(key, Keyframe):
                raise ValueError(f"CameraPath: keyframe {i} must be a Keyframe, got {type(key).__name__}")
        object.__setattr__(self, "keyframes", keys)
        object.__setattr__(self, "smooth", bool(self.smooth))
        object.__setattr__(self, "loop", bool(self.loop))
        duration = float(self.duration)
        if not (math.isfinite(duration) and duration > 0.0):
            raise ValueError(f"CameraPath: duration must be positive seconds, got {self.duration!r}")
        object.__setattr__(self, "duration", duration)
        object.__setattr__(self, "default_fov", _check_fov("CameraPath: default_fov", self.default_fov))
        # Control points, one row per key: eye (3), center (3), up (3), fov (1).
        controls = np.array(
            [
                [*k.eye, *k.center, *k.up, self.default_fov if k.fov is None else k.fov]
                for k in keys
            ],
            dtype=np.float64,
        )
        if self.loop and len(controls) > 1 and np.array_equal(controls[-1], controls[0]):
            controls = controls[:-1]  # the last key is the join of the loop
        controls.setflags(write=False)
        object.__setattr__(self, "_controls", controls)

    # ---------------------------------------------------------------- shape
    @property
    def num_keyframes(self) -> int:
        return len(self.keyframes)

    @property
    def num_segments(self) -> int:
        """Segments between keys that t in [0, 1] is spread over (0 for a still camera)."""
        n = len(self._controls)
        if n == 1:
            return 0
        return n if self.loop else n - 1

    def replace(self, **changes) -> "CameraPath":
        return dataclasses.replace(self, **changes)

    # ---------------------------------------------------------------- evaluation
    def _evaluate(self, ts: np.ndarray) -> np.ndarray:
        """Control-point rows (N, 10) at positions ts (N,), already wrapped or range-checked."""
        keys = self._controls
        n, segments = len(keys), self.num_segments
        if segments == 0:
            return np.repeat(keys, len(ts), axis=0)
        x = ts * segments
        nearest = np.rint(x)
        on_key = np.abs(x - nearest) <= _KEY_SNAP * segments
        seg = np.clip(np.floor(x).astype(np.int64), 0, segments - 1)
        u = np.where(on_key, 0.0, x - seg)[:, None]
        seg = np.where(on_key, nearest.astype(np.int64) % n if self.loop else np.minimum(nearest, n - 1), seg)
        seg = seg.astype(np.int64)

        def key(i):
            return keys[i % n] if self.loop else keys[np.clip(i, 0, n - 1)]

        p1, p2 = key(seg), key(seg + 1)
        if not self.smooth:
            out = p1 + u * (p2 - p1)
        else:
            p0, p3 = key(seg - 1), key(seg + 2)
            u2, u3 = u * u, u * u * u
            out = 0.5 * (
                2.0 * p1
                + (p2 - p0) * u
                + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * u2
                + (3.0 * p1 - p0 - 3.0 * p2 + p3) * u3
            )
        # Exactly the key where t is a key position (u = 0 above gives p1 bit for bit already;
        # this says it outright).
        out[on_key] = p1[on_key]
        # Catmull-Rom can overshoot the fov range between keys; keep it a valid angle.
        out[:, 9] = np.clip(out[:, 9], 1e-3, 180.0 - 1e-3)
        return out

    def _positions(self, t) -> np.ndarray:
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if not np.all(np.isfinite(ts)):
            raise ValueError(f"CameraPath: positions must be finite, got {ts.tolist()}")
        if self.loop:
            return np.mod(ts, 1.0)
        if np.any((ts < 0.0) | (ts > 1.0)):
            raise ValueError(f"CameraPath: positions must lie in [0, 1] for a path without loop, got {ts.tolist()}")
        return ts

    def camera_at(self, t: float, height: int = 1080, width: int = 1920, near: float = 0.01) -> Camera:
        """The camera at path position t in [0, 1] (any t wraps when the path loops)."""
        row = self._evaluate(self._positions(t))[0]
        return self._camera(row, float(t), height, width, near)

    def camera_at_time(self, seconds: float, height: int = 1080, width: int = 1920, near: float = 0.01) -> Camera:
        """Real-time playback: position seconds / duration, wrapped when looping, else clamped."""
        t = float(seconds) / self.duration
        return self.camera_at(t if self.loop else min(max(t, 0.0), 1.0), height, width, near)

    @staticmethod
    def positions(n_frames: int) -> np.ndarray:
        """Fixed-frame playback: frame f of N is at position f / (N - 1); N = 1 gives [0]."""
        if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
            raise ValueError(f"CameraPath: n_frames must be an int >= 1, got {n_frames!r}")
        if n_frames == 1:
            return np.zeros(1)
        return np.arange(n_frames, dtype=np.float64) / (n_frames - 1)

    def sample(self, n_frames: int) -> dict[str, np.ndarray]:
        """Fixed-frame playback as arrays: eye, target, up (N, 3) and fov_y_degrees (N,), float64."""
        rows = self._evaluate(self._positions(self.positions(n_frames)))
        return {"eye": rows[:, 0:3], "target": rows[:, 3:6], "up": rows[:, 6:9], "fov_y_degrees": rows[:, 9]}

    def cameras(self, n_frames: int, height: int = 1080, width: int = 1920, near: float = 0.01) -> list[Camera]:
        """Fixed-frame playback: the camera of every frame f of n_frames, at t = f / (N - 1)."""
        ts = self.positions(n_frames)
        rows = self._evaluate(self._positions(ts))
        return [self._camera(row, float(t), height, width, near) for row, t in zip(rows, ts)]

    @staticmethod
    def _camera(row: np.ndarray, t: float, height: int, width: int, near: float) -> Camera:
        try:
            return Camera(row[0:3], row[3:6], row[6:9], float(row[9]), height=height, width=width, near=near)
        except ValueError as error:
            raise ValueError(f"CameraPath: the interpolated camera at position {t:g} is invalid: {error}") from error

    # ---------------------------------------------------------------- text
    @classmethod
    def parse(cls, text: str, index: int = 0, *, source: str | None = None, default_fov: float = 45.0) -> "CameraPath":
        """The index-th path of `text` (every path in it is checked). Raises CameraPathError."""
        paths = cls.parse_all(text, source=source, default_fov=default_fov)
        if not -len(paths) <= index < len(paths):
            raise CameraPathError(
                f"path index {index} is out of range: the text holds {len(paths)} path(s)", source=source
            )
        return paths[index]

    @classmethod
    def parse_all(cls, text: str, *, source: str | None = None, default_fov: float = 45.0) -> list["CameraPath"]:
        """Every path of `text`, in order. Raises CameraPathError."""
        return _Parser(text, source, default_fov).paths()

    @classmethod
    def load(cls, path: str | os.PathLike, index: int = 0, *, default_fov: float = 45.0) -> "CameraPath":
        """The index-th path of a camera path file."""
        return cls.parse(_read(path), index, source=os.fspath(path), default_fov=default_fov)

    @classmethod
    def load_all(cls, path: str | os.PathLike, *, default_fov: float = 45.0) -> list["CameraPath"]:
        return cls.parse_all(_read(path), source=os.fspath(path), default_fov=default_fov)

    def to_text(self, multiline: bool = True) -> str:
        """The sample's canonical form; `parse(to_text())` gives back an equal path."""
        header = f"smooth {int(self.smooth)} loop {int(self.loop)} dur {_fmt(self.duration)}"
        keys = [k.to_text() for k in self.keyframes]
        if multiline:
            return header + " ;\n" + " ;\n".join("  " + k for k in keys) + "\n"
        return header + " ; " + " ; ".join(keys)

    @staticmethod
    def format_all(paths) -> str:
        """Several paths as one file's text."""
        return "".join(p.to_text(multiline=True) for p in paths)

    def save(self, path: str | os.PathLike) -> None:
        with open(path, "w", encoding="utf-8") as f:
            f.write(self.to_text())

    # ---------------------------------------------------------------- generators
    @classmethod
    def still(cls, eye, target, up=(0.0, 1.0, 0.0), fov: float = 45.0) -> "CameraPath":
        """A path of one keyframe: the same camera at every position."""
        return cls((Keyframe(eye, target, up, fov),))

    @classmethod
    def orbit(
        cls,
        center,
        radius: float,
        height: float,
        turns: float = 1.0,
        keyframes: int = 16,
        fov: float = 45.0,
        *,
        smooth: bool = True,
        duration: float = 10.0,
    ) -> "CameraPath":
        """Circle(s) around `center` in the xz plane at `height` above it, looking at it.

        `keyframes` is the number of keys per turn. A whole number of turns makes a loop (so
        t = 1 is the start again); otherwise the path ends at the last angle.
        """
        center = np.asarray(_vec3("center", center))
        if not (math.isfinite(radius) and radius > 0):
            raise ValueError(f"CameraPath.orbit: radius must be positive, got {radius!r}")
        if not (math.isfinite(turns) and turns > 0):
            raise ValueError(f"CameraPath.orbit: turns must be positive, got {turns!r}")
        if not isinstance(keyframes, int) or keyframes < 3:
            raise ValueError(f"CameraPath.orbit: keyframes must be an int >= 3 (per turn), got {keyframes!r}")
        closed = float(turns).is_integer()
        count = max(2, math.ceil(keyframes * turns))
        angles = 2.0 * math.pi * turns * (np.arange(count) / (count if closed else count - 1))
        keys = tuple(
            Keyframe(center + [radius * math.cos(a), height, radius * math.sin(a)], center, (0.0, 1.0, 0.0), fov)
            for a in angles
        )
        return cls(keys, smooth=smooth, loop=closed, duration=duration)

    @classmethod
    def flythrough(
        cls, bounds_min, bounds_max, fov: float = 45.0, *, duration: float = 20.0, low: float = 0.05
    ) -> "CameraPath":
        """A smooth path through a scene's bounding box that streaming sees from far, mid and
        near: it starts far away (about 5 box radii), comes in, skims low over the top of the
        box (`low` box radii above it) in two passes, then leaves to about 7 radii.
        """
        lo, hi = np.asarray(_vec3("bounds_min", bounds_min)), np.asarray(_vec3("bounds_max", bounds_max))
        if np.any(hi < lo):
            raise ValueError(f"CameraPath.flythrough: bounds_max {hi.tolist()} is below bounds_min {lo.tolist()}")
        c, half = (lo + hi) / 2.0, (hi - lo) / 2.0
        r = float(np.linalg.norm(half)) or 1.0
        half = np.maximum(half, 1e-3 * r)  # flat boxes still get a pass that moves
        top = hi[1] + low * r  # height of the close passes
        keys = [
            (c + r * np.array([-2.4, 1.5, 4.0]), c),  # far: the whole scene is small
            (c + r * np.array([-1.1, 0.7, 1.9]), c),  # mid
            ([c[0] - 0.6 * half[0], top, hi[2] + 0.2 * r], [c[0], lo[1], c[2]]),  # entering, low
            ([c[0] - 0.2 * half[0], top, c[2] + 0.3 * half[2]], [c[0] + 0.4 * half[0], lo[1], c[2] - 0.3 * half[2]]),
            ([c[0] + 0.4 * half[0], top, c[2] - 0.3 * half[2]], [hi[0], lo[1], lo[2]]),  # close
            (c + r * np.array([1.4, 0.8, -1.6]), c),  # leaving, looking back
            (c + r * np.array([4.0, 2.4, -5.2]), c),  # far again
        ]
        frames = tuple(Keyframe(eye, target, (0.0, 1.0, 0.0), fov) for eye, target in keys)
        return cls(frames, smooth=True, loop=False, duration=duration)


def _read(path) -> str:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except FileNotFoundError as error:
        raise CameraPathError("camera path file not found", source=os.fspath(path)) from error
    except (OSError, UnicodeDecodeError) as error:
        raise CameraPathError(f"cannot read camera path file: {error}", source=os.fspath(path)) from error


# ============================================================================ parser


@dataclass(frozen=True)
class _Token:
    kind: str  # one of "{", "}", ",", ";", "atom", "end"
    text: str
    line: int
    column: int

    def describe(self) -> str:
        return "the end of the text" if self.kind == "end" else repr(self.text)


def _tokens(text: str) -> list[_Token]:
    """Split into punctuation and atoms (runs of anything else), dropping spaces and comments."""
    out: list[_Token] = []
    line, column, i, n = 1, 1, 0, len(text)
    while i < n:
        ch = text[i]
        if ch == "\n":
            line, column, i = line + 1, 1, i + 1
        elif ch.isspace():
            column, i = column + 1, i + 1
        elif ch == "#":
            while i < n and text[i] != "\n":
                i += 1
                column += 1
        elif ch in "{},;":
            out.append(_Token(ch, ch, line, column))
            column, i = column + 1, i + 1
        else:
            start = i
            while i < n and not text[i].isspace() and text[i] not in "{},;#":
                i += 1
            out.append(_Token("atom", text[start:i], line, column))
            column += i - start
    out.append(_Token("end", "", line, column))
    return out


class _Parser:
    """Recursive descent over the tokens; every error names the token where it was found.

        text      := path*
        path      := header? ';'* keyframe (';'+ keyframe)* ';'*
        header    := (WORD NUMBER)+          WORD in smooth, loop, dur; each at most once
        keyframe  := vector ',' vector ',' vector (',' (vector | NUMBER))?
        vector    := '{' NUMBER (',' NUMBER)* '}'
    A header word after a keyframe (with or without the ';') starts the next path.
    """

    def __init__(self, text: str, source: str | None, default_fov: float):
        self.toks = _tokens(text)
        self.i = 0
        self.source = source
        self.default_fov = default_fov

    # -------------------------------------------------------------- helpers
    @property
    def tok(self) -> _Token:
        return self.toks[self.i]

    def advance(self) -> _Token:
        tok = self.toks[self.i]
        self.i = min(self.i + 1, len(self.toks) - 1)
        return tok

    def error(self, message: str, tok: _Token) -> CameraPathError:
        return CameraPathError(message, tok.line, tok.column, self.source)

    def number(self, tok: _Token, what: str) -> float:
        if tok.kind != "atom":
            raise self.error(f"expected a number for {what}, got {tok.describe()}", tok)
        if _NON_FINITE.fullmatch(tok.text):
            raise self.error(f"non-finite value {tok.text!r} for {what}", tok)
        if not _NUMBER.fullmatch(tok.text):
            raise self.error(f"bad number {tok.text!r} for {what}", tok)
        value = float(tok.text)
        if not math.isfinite(value):
            raise self.error(f"non-finite value {tok.text!r} for {what} (too large for a float)", tok)
        return value

    @staticmethod
    def is_word(tok: _Token) -> bool:
        starts_like_word = tok.kind == "atom" and (tok.text[0].isalpha() or tok.text[0] == "_")
        return starts_like_word and not _NON_FINITE.fullmatch(tok.text)

    # -------------------------------------------------------------- grammar
    def paths(self) -> list[CameraPath]:
        paths = []
        while True:
            while self.tok.kind == ";":
                self.advance()
            if self.tok.kind == "end" and paths:
                return paths
            paths.append(self.path())

    def path(self) -> CameraPath:
        start = self.tok
        header = self.header() if self.is_word(self.tok) else {}
        keys: list[Keyframe] = []
        while True:
            while self.tok.kind == ";":
                self.advance()
            if self.tok.kind == "end" or self.is_word(self.tok):
                break
            keys.append(self.keyframe())
            if self.tok.kind not in (";", "end") and not self.is_word(self.tok):  # a word: the next path
                raise self.error(f"expected ';' after a keyframe, got {self.tok.describe()}", self.tok)
        if not keys:
            where = self.tok if self.tok.kind != "end" or start.kind == "end" else start
            raise self.error("camera path has no keyframes", where)
        try:
            return CameraPath(tuple(keys), default_fov=self.default_fov, **header)
        except ValueError as error:  # only the fov default can still be wrong here
            raise self.error(str(error), start) from error

    def header(self) -> dict:
        values: dict = {}
        names = {"smooth": "smooth", "loop": "loop", "dur": "duration"}
        while self.is_word(self.tok):
            word = self.advance()
            if word.text not in _HEADER_WORDS:
                raise self.error(f"unknown header word {word.text!r} (expected smooth, loop or dur)", word)
            key = names[word.text]
            if key in values:
                raise self.error(f"header word {word.text!r} given twice", word)
            value_tok = self.tok
            if value_tok.kind != "atom":
                raise self.error(f"missing value after {word.text!r}, got {value_tok.describe()}", value_tok)
            self.advance()
            if word.text == "dur":
                seconds = self.number(value_tok, "dur")
                if seconds <= 0.0:
                    raise self.error(f"dur must be positive seconds, got {value_tok.text}", value_tok)
                values[key] = seconds
            else:
                if value_tok.text not in ("0", "1"):
                    raise self.error(f"{word.text} expects 0 or 1, got {value_tok.text!r}", value_tok)
                values[key] = value_tok.text == "1"
        return values

    def keyframe(self) -> Keyframe:
        start = self.tok
        if start.kind != "{":
            raise self.error(f"expected '{{' to start a keyframe's eye vector, got {start.describe()}", start)
        eye = self.vector("eye", 3)
        self.expect_comma("the eye vector")
        center = self.vector("center", 3)
        self.expect_comma("the center vector")
        up = self.vector("up", 3)
        fov = None
        if self.tok.kind == ",":
            self.advance()
            if self.tok.kind == "{":
                fov_tok = self.tok
                (fov,) = self.vector("fov", 1)
            else:
                fov_tok = self.advance()
                fov = self.number(fov_tok, "the fov")
            if not 0.0 < fov < 180.0:
                raise self.error(f"fov must lie in (0, 180) degrees, got {fov:g}", fov_tok)
        try:
            return Keyframe(tuple(eye), tuple(center), tuple(up), fov)
        except ValueError as error:
            message = str(error).removeprefix("Keyframe: ")
            raise self.error(f"invalid keyframe: {message}", start) from error

    def expect_comma(self, after: str) -> None:
        if self.tok.kind != ",":
            raise self.error(f"expected ',' after {after}, got {self.tok.describe()}", self.tok)
        self.advance()

    def vector(self, name: str, size: int) -> list[float]:
        opening = self.tok
        if opening.kind != "{":
            raise self.error(f"expected '{{' to start the {name} vector, got {opening.describe()}", opening)
        self.advance()
        values: list[float] = []
        what = f"the {name} vector"
        while True:
            tok = self.tok
            if tok.kind in ("{", ";", "end"):
                raise self.error(
                    f"missing '}}' to close {what} opened at line {opening.line}, column {opening.column}; "
                    f"got {tok.describe()}",
                    tok,
                )
            values.append(self.number(self.advance(), what))
            tok = self.tok
            if tok.kind == "}":
                self.advance()
                break
            if tok.kind == ",":
                self.advance()
                continue
            if tok.kind == "atom":
                raise self.error(f"expected ',' or '}}' in {what}, got {tok.describe()}", tok)
            raise self.error(
                f"missing '}}' to close {what} opened at line {opening.line}, column {opening.column}; "
                f"got {tok.describe()}",
                tok,
            )
        if len(values) != size:
            raise self.error(f"{what} has {len(values)} components, expected {size}", opening)
        return values
