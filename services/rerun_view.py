"""What a run looks like in the Rerun viewer: the entity layout, the blueprint every
recording carries, and the level of each event in the text log.

Entities (every service logs under these; time lines `tick` (the run's), `episode` (its
index: scrub it to step from episode to episode) and `sim_time`):

  <robot>/camera              the camera frame (JPEG-encoded), <robot>/camera/blobs the detections
  <robot>/obs/<object>/<f>    the observation of the robot's own detector (x, y, size, time, visible; Nao: yaw, pitch)
  <robot>/obs_as/pioneer/...  the Nao's observation adapted to the Pioneer's (the adapter's output)
  <robot>/decision/<f>        the controller's decision (forward, turn); <robot>/explore the explorer's
  <robot>/cmd/<f>             the API command; <robot>/head_cmd, <robot>/joints the Nao's head
  <robot>/pose/<f>            the simulator's pose (x, y, heading, ...)
  <robot>/events              text log of the run: crashes and faults ERROR, timeouts, swaps WARN
  map/...                     the top-down map, in metres, its own 2D space (never the camera's):
                              walls, target face, ball, robot with heading and field of view;
                              map/path/now/<block> the episode's path so far, and at its end
                              map/path/episode_<k> its whole path, both in the episode's colour

The map is drawn north up: Rerun's 2D views put +y down, so `map` entities are logged with
y negated (`map_xy`); the numbers on the map are metres, with y's sign flipped.
"""
from __future__ import annotations

import math

from bus_schema import robot_kind

# Per-episode path colours (Rerun's default palette is per entity; these repeat every 10).
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
           (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
PATH_BLOCK = 50  # ticks of path per entity: a path is re-logged in blocks, never whole every tick
FOV_LENGTH_M = 1.2  # how far the field-of-view wedge reaches on the map

# Text-log levels: what goes wrong stands out, routine lines do not.
ERROR_EVENTS = {"fault", "crash", "service_died", "recording_fault", "failed"}
WARN_EVENTS = {"cmd_timeout", "hold", "health", "swap", "restart", "interrupted", "lost", "timeout"}
QUIET_EVENTS = {"episode_start"}
WARN_OUTCOMES = {"lost", "timeout", "interrupted"}


def event_level(name: str, data: dict | None = None) -> str:
    """The Rerun TextLog level of an event on rg/<robot>/events."""
    data = data or {}
    outcome = data.get("outcome")
    if name in ERROR_EVENTS or outcome == "crash":
        return "ERROR"
    if name in WARN_EVENTS or outcome in WARN_OUTCOMES:
        return "WARN"
    if name in QUIET_EVENTS:
        return "DEBUG"
    return "INFO"


def episode_colour(episode: int) -> tuple:
    return PALETTE[max(0, int(episode)) % len(PALETTE)]


def map_xy(x: float, y: float) -> list:
    """World metres -> map coordinates (north up in Rerun's y-down 2D view)."""
    return [float(x), -float(y)]


# Line colours by field, the same in every plot. The plots have no legend (it would cover
# them): hovering a plot names each line; the README has the key.
BLUE, ORANGE, GREY, RED, GREEN, PURPLE, BROWN, TEAL = ((31, 119, 180), (255, 127, 14), (150, 150, 150),
                                                      (214, 39, 40), (44, 160, 44), (148, 103, 189),
                                                      (140, 86, 75), (23, 190, 207))
FIELD_COLOURS = {"x": BLUE, "y": ORANGE, "visible": GREY, "time": (90, 90, 90), "forward": BLUE, "turn": ORANGE,
                 "strafe": GREEN, "v": BLUE, "w": ORANGE, "yaw": PURPLE, "pitch": BROWN, "heading": GREEN}


def series_name(path: str) -> str:
    """The name of a scalar entity's line: `nao/obs/target/x` -> "target x",
    `nao/obs_as/pioneer/target/x` -> "target x (as Pioneer)"."""
    parts = path.strip("/").split("/")
    name = " ".join(parts[-2:])
    if "obs_as" in parts:
        name += f" (as {parts[parts.index('obs_as') + 1].capitalize()})"
    return name


def series_colour(path: str) -> tuple:
    """A line's colour: by field; an object's size by object (target red, obstacle green); the
    head's joints a lighter shade of its command's."""
    parts = path.strip("/").split("/")
    field = parts[-1]
    if field == "size":
        return RED if "target" in parts else GREEN
    c = FIELD_COLOURS.get(field, TEAL)
    if "joints" in parts:
        c = tuple(min(255, v + 70) for v in c)
    return c


# ---- logging the map ------------------------------------------------------------------
def log_scene(rr, log, world) -> None:
    """Walls, target face and ball of an episode's world (at its first tick). `log(path,
    archetype)` is the service's (or a recording stream's) log function."""
    x0, y0, x1, y1 = world.cfg.arena
    log("map/walls", rr.LineStrips2D([[map_xy(x0, y0), map_xy(x1, y0), map_xy(x1, y1), map_xy(x0, y1),
                                       map_xy(x0, y0)]], colors=[(160, 160, 160)], radii=0.02))
    f = world.target_face
    log("map/target", rr.LineStrips2D([[map_xy(*f[0][:2]), map_xy(*f[1][:2])]], colors=[(220, 30, 30)],
                                      radii=0.03, labels=["target"]))
    if world.obstacle_pos is not None:
        log("map/obstacle", rr.Points2D([map_xy(*world.obstacle_pos[:2])], radii=world.cfg.ball_r,
                                        colors=[(30, 180, 30)], labels=["ball"]))
    else:
        log("map/obstacle", rr.Clear(recursive=False))


def log_pose(rr, log, robot: str, episode: int, pose: dict, cam_pose, hfov_deg: float, path: list) -> None:
    """The robot on the map at one tick: body, heading, field of view and the episode's path
    so far (re-logged in blocks of PATH_BLOCK ticks: a tick costs O(PATH_BLOCK), not O(path))."""
    colour = episode_colour(episode)
    p = map_xy(pose["x"], pose["y"])
    log("map/robot", rr.Points2D([p], radii=0.12, colors=[colour], labels=[robot]))
    h = pose["heading"]
    log("map/robot/heading", rr.Arrows2D(origins=[p], vectors=[[0.35 * math.cos(h), -0.35 * math.sin(h)]],
                                         colors=[colour], radii=0.02))
    cx, cy, yaw = cam_pose[0], cam_pose[1], cam_pose[3]
    half = math.radians(hfov_deg) / 2
    left = map_xy(cx + FOV_LENGTH_M * math.cos(yaw + half), cy + FOV_LENGTH_M * math.sin(yaw + half))
    right = map_xy(cx + FOV_LENGTH_M * math.cos(yaw - half), cy + FOV_LENGTH_M * math.sin(yaw - half))
    log("map/robot/fov", rr.LineStrips2D([[left, map_xy(cx, cy), right]], colors=[(240, 200, 60)], radii=0.008))
    n = len(path)
    if n:
        b = (n - 1) // PATH_BLOCK
        seg = path[max(0, b * PATH_BLOCK - 1):n]  # one point of overlap joins the blocks
        log(f"map/path/now/{b:02d}", rr.LineStrips2D([[map_xy(x, y) for x, y in seg]], colors=[colour], radii=0.015))


def start_path(rr, log) -> None:
    """A new episode: the path so far starts empty (its blocks are reused episode to episode)."""
    log("map/path/now", rr.Clear(recursive=True))


def end_path(rr, log, episode: int, path: list) -> None:
    """An episode's whole path, once, at its end: it stays on the map in the episode's colour."""
    if path:
        log(f"map/path/episode_{episode:04d}", rr.LineStrips2D([[map_xy(x, y) for x, y in path]],
                                                                colors=[episode_colour(episode)], radii=0.015))


# ---- the blueprint --------------------------------------------------------------------
def _plot(rrb, name: str, origin: str, contents="$origin/**"):
    return rrb.TimeSeriesView(name=name, origin=origin, contents=contents, plot_legend=rrb.PlotLegend(visible=False))


def _obs_views(rrb, robot: str, base: str, title: str) -> list:
    fields = ("x", "y", "visible")
    views = [_plot(rrb, f"{obj}{title}", f"/{robot}/{base}/{obj}", [f"$origin/{f}" for f in fields])
             for obj in ("target", "obstacle")]
    views.append(_plot(rrb, f"size{title}", f"/{robot}/{base}", ["$origin/target/size", "$origin/obstacle/size"]))
    return views


def blueprint(robot: str, kind: str | None = None, services=()):
    """The layout of a run of `robot` (its kind: the name without digits) with these
    services (names, as in the stack file; empty: all a stack of that kind may have).

    Top: the camera with its detections beside the map. Middle, columns in the thesis's
    order: observation (the Nao: native and adapted side by side), decision and command.
    Bottom, full width: the run's text log.
    """
    import rerun.blueprint as rrb
    kind = kind or robot_kind(robot)
    from sim.bodies import SOURCE, BodyError, load_body
    try:
        body = load_body(kind)
        head, adapted = body.head, body.name != SOURCE
    except BodyError:  # a robot of no declared body: the views its services' keys fill
        head, adapted = "gaze" in services, "adapter" in services
    services = set(services) or {"detector", "adapter", "gaze", "controller", "action_mapper"}
    scenes = rrb.Horizontal(
        rrb.Spatial2DView(name=f"{robot} camera and detections", origin=f"/{robot}/camera"),
        rrb.Spatial2DView(name="map (metres, north up; a path per episode)", origin="/map",
                          background=(25, 25, 30)),
        column_shares=[1, 1])
    groups = []
    if "detector" in services:
        groups.append(rrb.Vertical(*_obs_views(rrb, robot, "obs", " (native)" if adapted else ""),
                                   name="observation (x blue, y orange, visible grey; size: target red, obstacle green)"))
    if "adapter" in services and adapted:
        groups.append(rrb.Vertical(*_obs_views(rrb, robot, "obs_as/pioneer", " (as Pioneer)"),
                                   name="observation adapted to the Pioneer's"))
    right = []
    if "controller" in services:
        right.append(_plot(rrb, "decision", f"/{robot}/decision"))
    if "explorer" in services:
        right.append(_plot(rrb, "exploration", f"/{robot}/explore"))
    right.append(_plot(rrb, "command", f"/{robot}/cmd"))
    if head:
        right.append(_plot(rrb, "head (rad)", f"/{robot}", ["$origin/head_cmd/**", "$origin/joints/yaw",
                                                            "$origin/joints/pitch"]))
    if "drive" in services:
        right.append(_plot(rrb, "pose", f"/{robot}/pose"))
    groups.append(rrb.Vertical(*right, name="decision (forward blue, turn orange) and command (v / forward blue, "
                                            "w / turn orange, strafe green)"))
    log_view = rrb.TextLogView(name="events: crashes and faults ERROR; timeouts, swaps WARN", origin=f"/{robot}/events")
    return rrb.Blueprint(
        rrb.Vertical(scenes, rrb.Horizontal(*groups), log_view, row_shares=[3.2, 4.6, 2.2]),
        # following: a live run shows its newest tick, a file opens at its end (scrub back from there)
        rrb.TimePanel(state="collapsed", timeline="tick", play_state="following"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
    )


def save_blueprint(path, robot: str, kind: str | None = None, services=()) -> str:
    """A blueprint-only .rbl file (merged into the run's .rrd by the launcher)."""
    blueprint(robot, kind, services).save("robograft", str(path))
    return str(path)


def send_blueprint(url: str, recording_id: str, robot: str, kind: str | None = None, services=()) -> None:
    """Send the blueprint to a viewer (`--rerun connect`); blocks a few seconds if none listens."""
    import rerun as rr
    rec = rr.RecordingStream("robograft", recording_id=recording_id)
    rec.connect_grpc(url, default_blueprint=blueprint(robot, kind, services))
    try:
        rec.flush(timeout_sec=10.0)  # on its way to the viewer before the stream closes
    except Exception as e:  # noqa: BLE001 - no viewer: the run goes on without its layout
        import logging
        logging.getLogger("robograft").warning("the Rerun blueprint did not reach %s: %s", url, e)
    rec.disconnect()
