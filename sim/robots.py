"""Robot bodies known to the simulator: a body's declaration (sim/bodies/) -> (body, camera config)."""
from __future__ import annotations


def make_robot(kind):
    """A fresh simulator body and its camera, from a declared body's name, a body file's path, or a Body."""
    from sim.bodies import load_body
    body = load_body(kind)
    return body.make(), body.camera
