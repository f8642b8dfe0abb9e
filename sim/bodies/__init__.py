"""Bodies as data: a robot body is one declaration file, loaded and checked here.

`load_body(name_or_path)` reads `sim/bodies/<name>.yaml` (or a YAML file anywhere) and returns a
`Body`: its locomotion model and parameters, its command API, its camera (mount and optics), its
head or none, and its detector's colour profile. `docs/bodies.md` documents every field. A file
with an unknown key, a missing one, or a value outside its range is refused with a `BodyError`
naming the file, the field and what is allowed.

Locomotion models (the simulator classes that read them):

| model | class | commands (API) |
|---|---|---|
| differential | sim.pioneer.Pioneer (PioneerConfig) | v (m/s), w (rad/s) |
| legged | sim.nao.Nao (NaoConfig) | forward, strafe, turn in [-1, 1] |
| holonomic | sim.holonomic.Holonomic (HolonomicConfig) | forward, strafe, turn in [-1, 1] |

Wire formats: the bus's sample types (bus_schema) are still two, the Pioneer's and the Nao's;
a body names the one it speaks through `obs_format` (a body with a head speaks the Nao's
observation, one without the Pioneer's) and `cmd_format` (v, w is the Pioneer's command,
forward/strafe/turn the Nao's).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from sim.camera import CameraConfig
from userfile import UnknownKeyError, refuse_unknown

BODY_DIR = Path(__file__).parent
OBJECTS = ("target", "obstacle")
SOURCE = "pioneer"
"""The body the controllers were written for (thesis chapter 3): the one whose observation format
every adapter maps into, and whose camera the success judge looks through."""


class BodyError(ValueError):
    pass


def _model_classes():
    from sim.holonomic import Holonomic, HolonomicConfig
    from sim.nao import Nao, NaoConfig
    from sim.pioneer import Pioneer, PioneerConfig
    return {"differential": (Pioneer, PioneerConfig), "legged": (Nao, NaoConfig),
            "holonomic": (Holonomic, HolonomicConfig)}


# The camera mount's keys in a body file -> the locomotion config's field, per model.
MOUNT = {
    "differential": {"height": "camera_height", "forward": "camera_forward", "tilt_deg": "camera_tilt_deg"},
    "holonomic": {"height": "camera_height", "forward": "camera_forward", "tilt_deg": "camera_tilt_deg"},
    "legged": {"torso_height": "torso_height", "neck_offset": "neck_offset", "forward": "camera_forward",
               "up": "camera_up", "tilt_deg": "camera_tilt_deg"},
}
# A head's keys -> the config's field (only the legged model has a head).
HEAD = {"yaw_limits_deg": "yaw_limits_deg", "pitch_limits_deg": "pitch_limits_deg",
        "shell_limits": "shell_limits", "noload_deg_s": "head_noload_deg_s",
        "speed_fraction": "head_speed_fraction"}
COMMANDS = {"differential": ("v", "w"), "legged": ("forward", "strafe", "turn"),
            "holonomic": ("forward", "strafe", "turn")}

# Allowed ranges of every numeric field, by the config's field name (inclusive; units in docs).
# A pair field's both numbers lie in the range. The wire's own bounds cap the speeds: a
# Pioneer-format command carries v in [-2, 2] m/s and w in [-5, 5] rad/s.
RANGES = {
    # shared
    "mass": (0.1, 500.0), "radius": (0.03, 1.0),
    "max_accel": (0.01, 50.0), "max_ang_accel": (0.01, 100.0),
    "camera_height": (0.05, 3.0), "camera_forward": (-1.0, 1.0), "camera_tilt_deg": (-60.0, 60.0),
    # differential
    "wheel_base": (0.02, 2.0), "max_v": (0.01, 2.0), "max_w": (0.01, 5.0),
    # holonomic
    "max_forward": (0.001, 2.0), "max_strafe": (0.001, 2.0), "max_turn": (0.01, 5.0),
    # legged
    "step_hz": (0.1, 10.0), "max_backward": (0.001, 2.0), "max_step_change": (0.01, 1.0),
    "start_lag_s": (0.0, 5.0), "deadband": (0.0, 0.5), "velocity_modulation": (0.0, 1.0),
    "drift_turn_per_m": (-2.0, 2.0), "drift_strafe_per_m": (-1.0, 1.0),
    "step_length_noise": (0.0, 1.0), "step_heading_noise": (0.0, 0.5),
    "sway_m": (0.0, 0.2), "roll_deg": (0.0, 30.0), "bob_m": (0.0, 0.2), "pitch_deg": (0.0, 30.0),
    "yaw_deg": (0.0, 30.0), "heel_strike_deg": (0.0, 30.0),
    "yaw_limits_deg": (-180.0, 180.0), "pitch_limits_deg": (-90.0, 90.0),
    "head_noload_deg_s": (1.0, 2000.0), "head_speed_fraction": (0.001, 1.0),
    "torso_height": (0.05, 3.0), "neck_offset": (0.0, 1.0), "camera_up": (-1.0, 1.0),
}
CAMERA_RANGES = {"width": (16, 1920), "height": (16, 1080), "hfov_deg": (10.0, 170.0), "vfov_deg": (10.0, 170.0),
                 "k1": (-1.0, 1.0), "k2": (-1.0, 1.0), "colour_matrix": (-2.0, 2.0),
                 "colour_offset": (-100.0, 100.0), "noise_std": (0.0, 50.0), "brightness_jitter": (0.0, 50.0),
                 "noise_bank": (1, 256)}
HSV_MAX = (179, 255, 255)


@dataclass(frozen=True)
class ApiField:
    name: str
    min: float
    max: float
    unit: str


@dataclass(frozen=True)
class Body:
    """A validated body declaration."""
    name: str
    model: str
    config: object  # PioneerConfig | NaoConfig | HolonomicConfig
    camera: CameraConfig
    api: tuple  # ApiField, in the command's order
    head: bool
    detector: dict  # {"min_area_px": int, "target": ((lo, hi), ...), "obstacle": (...)}
    source: str  # where it was read from (a file, or "<dict>")
    description: str = ""

    @property
    def obs_format(self) -> str:
        return "nao" if self.head else "pioneer"

    @property
    def cmd_format(self) -> str:
        return "pioneer" if self.model == "differential" else "nao"

    @property
    def command_fields(self) -> tuple:
        return tuple(f.name for f in self.api)

    @property
    def radius(self) -> float:
        return self.config.radius

    def make(self):
        """A fresh simulator body of this declaration."""
        cls, _ = _model_classes()[self.model]
        bot = cls(self.config)
        bot.kind = self.name
        return bot

    def with_footprint(self, other: "Body") -> "Body":
        """This body given `other`'s footprint (its collision radius), everything else its own:
        what only a simulation can do, to separate what a body's size changes from what a
        migration loses (docs/migrations.md)."""
        cfg = dataclasses.replace(self.config, radius=other.config.radius)
        return dataclasses.replace(self, config=cfg, name=f"{self.name}", source=f"{self.source} (footprint of {other.name})")


class BodyKeyError(UnknownKeyError, BodyError):
    """A key a body file does not have (userfile's message: the key, the known ones closest first)."""


def _keys(where: str, d, known, required=()) -> None:
    if not isinstance(d, dict):
        raise BodyError(f"{where}: expected a mapping, got {type(d).__name__}")
    refuse_unknown(d, known, where, BodyKeyError)
    missing = [k for k in required if k not in d]
    if missing:
        raise BodyError(f"{where}: missing {', '.join(missing)}")


def _num(where: str, v, lo, hi, integer: bool = False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise BodyError(f"{where}: expected {'an integer' if integer else 'a number'} in [{lo}, {hi}], got {v!r}")
    if not math.isfinite(v) or not lo <= v <= hi:
        raise BodyError(f"{where}: {v!r} is outside the allowed range [{lo}, {hi}]")
    return int(v) if integer else float(v)


def _value(where: str, v, default, rng, ordered: bool = False):
    """A config field's value, typed like its default and checked against its range."""
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise BodyError(f"{where}: expected true or false, got {v!r}")
        return v
    if isinstance(default, tuple):
        if not isinstance(v, (list, tuple)) or len(v) != len(default):
            raise BodyError(f"{where}: expected a list of {len(default)} numbers in [{rng[0]}, {rng[1]}], got {v!r}")
        out = tuple(_num(f"{where}[{i}]", a, *rng) for i, a in enumerate(v))
        if ordered and out[0] > out[1]:
            raise BodyError(f"{where}: {list(out)} is not [low, high]")
        return out
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BodyError(f"{where}: expected a number in [{rng[0]}, {rng[1]}], got {v!r}")
    return _num(where, v, *rng)


def _config(source: str, model: str, values: dict, shown: dict):
    """The model's config from `values` (config field -> value); `shown` says where each was written."""
    _, cfg_cls = _model_classes()[model]
    fields = {f.name: f for f in dataclasses.fields(cfg_cls)}
    out = {}
    for name, v in values.items():
        out[name] = _value(f"{source}: {shown[name]}", v, fields[name].default, RANGES.get(name),
                           ordered=name.endswith("_limits_deg"))
    try:
        return cfg_cls(**out)
    except ValueError as e:  # the config's own cross-field checks (NaoConfig.__post_init__)
        raise BodyError(f"{source}: locomotion: {e}") from None


def _camera(where: str, d: dict) -> CameraConfig:
    fields = {f.name: f.default for f in dataclasses.fields(CameraConfig)}
    out = {}
    for k, v in d.items():
        w = f"{where}.{k}"
        lo, hi = CAMERA_RANGES[k]
        if k == "colour_matrix":
            if not isinstance(v, (list, tuple)) or len(v) != 3:
                raise BodyError(f"{w}: expected 3 rows of 3 numbers in [{lo}, {hi}], got {v!r}")
            out[k] = tuple(_value(f"{w}[{i}]", row, (0.0, 0.0, 0.0), (lo, hi)) for i, row in enumerate(v))
        elif k == "colour_offset":
            out[k] = _value(w, v, (0.0, 0.0, 0.0), (lo, hi))
        elif k == "vfov_deg" and v is None:
            out[k] = None
        else:
            out[k] = _num(w, v, lo, hi, integer=isinstance(fields[k], int))
    cam = CameraConfig(**out)
    if cam.width * cam.height > 1920 * 1080:
        raise BodyError(f"{where}: {cam.width}x{cam.height} is over the 1920x1080 pixels a frame may have")
    return cam


def _boxes(where: str, v) -> tuple:
    if not isinstance(v, (list, tuple)) or not 1 <= len(v) <= 2:
        raise BodyError(f"{where}: expected one or two HSV boxes [[h, s, v], [h, s, v]] (two where a hue wraps past 179)")
    out = []
    for i, box in enumerate(v):
        w = f"{where}[{i}]"
        if not isinstance(box, (list, tuple)) or len(box) != 2:
            raise BodyError(f"{w}: expected [[h, s, v] low, [h, s, v] high], got {box!r}")
        lo_hi = []
        for j, corner in enumerate(box):
            if not isinstance(corner, (list, tuple)) or len(corner) != 3:
                raise BodyError(f"{w}[{j}]: expected [h, s, v], got {corner!r}")
            lo_hi.append(tuple(_num(f"{w}[{j}][{c}]", x, 0, HSV_MAX[c], integer=True) for c, x in enumerate(corner)))
        if any(a > b for a, b in zip(*lo_hi)):
            raise BodyError(f"{w}: the low corner {list(lo_hi[0])} is above the high one {list(lo_hi[1])}")
        out.append(tuple(lo_hi))
    return tuple(out)


def parse_body(d, source: str = "<dict>") -> Body:
    """A Body from a declaration's mapping; raises BodyError naming `source`, the field and the rule."""
    _keys(source, d, ("name", "description", "locomotion", "camera", "head", "api", "detector"),
          ("name", "locomotion", "camera", "head", "api", "detector"))
    name = d["name"]
    if not isinstance(name, str) or not name.isidentifier() or not name.islower() or len(name) > 32:
        raise BodyError(f"{source}: name: {name!r} must be a lowercase identifier of at most 32 characters "
                        "(it names the bus keys, rg/<name>/...)")
    desc = d.get("description", "")
    if not isinstance(desc, str):
        raise BodyError(f"{source}: description: expected text, got {desc!r}")
    loc = d["locomotion"]
    if not isinstance(loc, dict) or "model" not in loc:
        raise BodyError(f"{source}: locomotion: expected a mapping with a model ({', '.join(MOUNT)})")
    model = loc["model"]
    if not isinstance(model, str) or model not in MOUNT:
        raise BodyError(f"{source}: locomotion.model: {model!r} is not a locomotion model; known: {', '.join(MOUNT)}")
    _, cfg_cls = _model_classes()[model]
    mount_fields, head_fields = set(MOUNT[model].values()), set(HEAD.values())
    own = [f.name for f in dataclasses.fields(cfg_cls) if f.name not in mount_fields | head_fields]
    values = {k: v for k, v in loc.items() if k != "model"}
    _keys(f"{source}: locomotion (model {model})", values, own, own)
    shown = {k: f"locomotion.{k}" for k in values}
    shown.update({f: f"camera.mount.{k}" for k, f in MOUNT[model].items()})
    shown.update({f: f"head.{k}" for k, f in HEAD.items()})

    cam = d["camera"]
    _keys(f"{source}: camera", cam, ("mount",) + tuple(CAMERA_RANGES), ("mount",))
    _keys(f"{source}: camera.mount", cam["mount"], MOUNT[model], MOUNT[model])
    values.update({MOUNT[model][k]: v for k, v in cam["mount"].items()})
    camera = _camera(f"{source}: camera", {k: v for k, v in cam.items() if k != "mount"})

    head = d["head"]
    if model == "legged":
        _keys(f"{source}: head", head, HEAD, HEAD)
        values.update({HEAD[k]: v for k, v in head.items()})
    elif head is not None:
        raise BodyError(f"{source}: head: a {model} body has no head model; write head: null")
    config = _config(source, model, values, shown)

    api = d["api"]
    names = COMMANDS[model]
    if not isinstance(api, list) or [a.get("name") if isinstance(a, dict) else None for a in api] != list(names):
        raise BodyError(f"{source}: api: a {model} body's commands are {', '.join(names)}, in that order, "
                        "each {name, min, max, unit}")
    fields = []
    for i, a in enumerate(api):
        w = f"{source}: api[{i}] ({a['name']})"
        _keys(w, a, ("name", "min", "max", "unit"), ("name", "min", "max", "unit"))
        lo, hi = _num(f"{w}.min", a["min"], -1e3, 1e3), _num(f"{w}.max", a["max"], -1e3, 1e3)
        if model == "differential":
            lim = config.max_v if a["name"] == "v" else config.max_w
            want, unit = (-lim, lim), ("m/s" if a["name"] == "v" else "rad/s")
        else:
            want, unit = (-1.0, 1.0), "1"
        if (lo, hi) != want:
            raise BodyError(f"{w}: range [{lo:g}, {hi:g}] must be [{want[0]:g}, {want[1]:g}]: what the "
                            f"{model} model accepts (" + ("its locomotion speed limit" if model == "differential"
                                                          else "a fraction of its top speed") + ")")
        if a["unit"] != unit:
            raise BodyError(f"{w}.unit: {a['unit']!r}; a {model} body's {a['name']} is in {unit!r}")
        fields.append(ApiField(a["name"], lo, hi, unit))

    det = d["detector"]
    _keys(f"{source}: detector", det, ("min_area_px",) + OBJECTS, ("min_area_px",) + OBJECTS)
    detector = {"min_area_px": _num(f"{source}: detector.min_area_px", det["min_area_px"], 1, 10**6, integer=True)}
    for o in OBJECTS:
        detector[o] = _boxes(f"{source}: detector.{o}", det[o])
    return Body(name, model, config, camera, tuple(fields), model == "legged", detector, source, desc)


def body_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        return p
    return BODY_DIR / f"{name_or_path}.yaml"


def known_bodies() -> list[str]:
    return sorted(p.stem for p in BODY_DIR.glob("*.yaml"))


_CACHE: dict = {}


def load_body(name_or_path) -> Body:
    """The body declared by `sim/bodies/<name>.yaml`, or by a body file anywhere; a Body passes through."""
    if isinstance(name_or_path, Body):
        return name_or_path
    path = body_path(name_or_path)
    key = str(path.resolve()) if path.exists() else str(path)
    if key in _CACHE:
        return _CACHE[key]
    if not path.is_file():
        raise BodyError(f"no body {str(name_or_path)!r}: {path} is not a file; declared bodies: {', '.join(known_bodies())}")
    try:
        d = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise BodyError(f"{path}: not YAML ({e})") from None
    shown = path.name if path.parent.resolve() == BODY_DIR.resolve() else str(path)
    body = parse_body(d, f"sim/bodies/{shown}" if path.parent.resolve() == BODY_DIR.resolve() else shown)
    _CACHE[key] = body
    return body
