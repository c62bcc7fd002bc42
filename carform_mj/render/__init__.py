"""Videos and stills of a rollout: the MuJoCo world re-posed from the record, with overlays.

Rendering never steps physics. For every frame the cars' ``qpos`` is set from the recorded pose
(x, y, θ, the steering joints from β, the wheel spin integrated from the distance each wheel centre
travelled), then ``mj_kinematics`` and ``mj_camlight`` place the bodies and cameras, and
:class:`mujoco.Renderer` draws the scene. A video rendered from ``rollout.npz`` is therefore the same,
frame for frame, as one rendered from the live rollout (tested). Frame ``k`` shows the simulated
instant ``t0 + k·speed/fps`` (video time = simulated time / ``speed``); between recorded samples the
state is interpolated linearly (angles unwrapped first).

Overlays are extra geoms appended to ``renderer.scene`` after ``update_scene`` (so they are lit,
depth-tested and shadowed like the cars): a fading trail of each robot's α over the last
:data:`TRAIL_SECONDS`, the desired trajectory m(t) (marching) and a marker at the current m(t), the
formation graph's edges between neighbours' α, and a ring at each robot's desired α. A text box
(time, playback speed, mean tracking error, which robots are saturated) is drawn onto the pixels
with Pillow's built-in font.

Ideal vs physics: a ``ghost`` rollout (typically the kinematic one) is drawn as a second set of N
translucent cars, in the same colours, in the same world: :func:`build_render_world` builds the
scene with 2N cars whose second half has translucent materials. Nothing is stepped, so the
overlapping collision envelopes do not matter.

Headless OpenGL: :func:`ensure_gl` picks a backend before the first renderer is made: with no
display, EGL (Mesa's llvmpipe on a machine without a GPU), else OSMesa; see ``docs/rendering.md``
for the Debian packages. Every output is written to a temporary file and renamed when complete
(:func:`carform_mj.io.atomic_path`): a failed encoder, a full disk or an interrupt leaves the
previous file, never a partial one.

The package's modules, each importable on its own (this one re-exports their public API):

==============  =================================================================================
``gl``          OpenGL backend selection (:func:`ensure_gl`, :func:`check_display`), :class:`RenderError`
``scene``       the world (:func:`build_render_world`, :data:`QUALITIES`) and the rollout posed in it
``cameras``     the following ``top`` and ``chase`` cameras
``overlays``    trails, m(t), graph edges, desired-α rings, the text box
``video``       :class:`RolloutRenderer`, :func:`render_rollout`, the MP4 / GIF / PNG writers
``viewer``      :func:`view`, the interactive replay
==============  =================================================================================
"""

from carform_mj.render.cameras import CAMERAS
from carform_mj.render.gl import GL_PACKAGES, RenderError, check_display, ensure_gl, has_display
from carform_mj.render.overlays import TRAIL_SECONDS
from carform_mj.render.scene import QUALITIES, SHADOW_HALF_WIDTH, Quality, RolloutScene, build_render_world
from carform_mj.render.video import (
    DEFAULT_FPS,
    MAX_SIZE,
    MAX_VIDEO_SECONDS,
    MIN_SIZE,
    RolloutRenderer,
    default_speed,
    frame_times,
    frames,
    load_run,
    parse_size,
    render_rollout,
    write_gif,
    write_png,
    write_video,
)
from carform_mj.render.viewer import view

__all__ = [
    "CAMERAS",
    "DEFAULT_FPS",
    "GL_PACKAGES",
    "MAX_SIZE",
    "MAX_VIDEO_SECONDS",
    "MIN_SIZE",
    "QUALITIES",
    "SHADOW_HALF_WIDTH",
    "TRAIL_SECONDS",
    "Quality",
    "RenderError",
    "RolloutRenderer",
    "RolloutScene",
    "build_render_world",
    "check_display",
    "default_speed",
    "ensure_gl",
    "frame_times",
    "frames",
    "has_display",
    "load_run",
    "parse_size",
    "render_rollout",
    "view",
    "write_gif",
    "write_png",
    "write_video",
]
