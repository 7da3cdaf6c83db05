"""Configuration: dataclasses with documented fields, YAML loading, ``--set`` overrides, validation.

Owns the schema and the defaults (the paper's values). A YAML file may name a parent with
``defaults: base.yaml`` (resolved next to the file) and then lists only what it changes. Every key
is checked against the dataclasses: an unknown key, a wrong type or a value out of range raises
``ConfigError`` with one line naming the key and where it came from (the file, or the ``--set``
item). A field's ``evaluation_only`` metadata names values that only ``pacman-eval`` uses (training
refuses them) and how to get them: an error message lists them apart from the trainable ones. This module must not
import the simulator or torch.
"""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from pacman_rl import PROJECT_ROOT

CONFIG_DIR = PROJECT_ROOT / "configs"
Range = tuple[float, float]


class ConfigError(ValueError):
    """A malformed config: the message is one line naming the file (or the ``--set`` item) and key."""


@dataclass
class SimCfg:
    """Physics of one world (SPEC §1, §2)."""

    timestep: float = 0.005
    """Physics step, s."""
    substeps: int = 4
    """Physics steps per control step (control at 1 / (timestep * substeps) = 50 Hz)."""
    solver_iterations: int = 10
    """Newton solver iterations."""
    ls_iterations: int = 20
    """Line-search iterations."""
    nconmax: int = 48
    """Contacts allocated per world (feet on the floor use ≈14; a hit and self-contacts a few)."""
    njmax: int = 192
    """Constraint rows allocated per world (pyramidal contacts take 4 rows each with condim 3)."""
    self_collision: bool = True
    """Robot collision geoms collide with each other (needed for the self-collision penalty)."""
    cuda_graph: bool = False
    """On CUDA, capture the whole control step (torch work and warp kernels) as one CUDA graph.
    Off by default: not yet verified on a GPU (the physics substeps are always one warp graph)."""
    ball_mass: float = 0.136
    """Foam dodgeball mass, kg, whatever its radius."""
    camera_fovy: float = 54.0
    """Head camera vertical field of view, degrees (ZED Mini at VGA; SPEC §2)."""
    camera_pitch: float = 20.0
    """Head camera upward pitch about the torso's y axis, degrees."""
    camera_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Head camera position offset from its mount, m (torso frame: x forward, y left, z up); 0 is
    the trained camera (a mount perturbation for ``pacman-eval --camera-perturb``)."""
    camera_roll: float = 0.0
    """Head camera roll about its viewing axis, degrees (a mount perturbation; 0 trained)."""
    camera_yaw: float = 0.0
    """Head camera yaw about the torso's z axis, degrees (a mount perturbation; 0 trained)."""
    gimbal_range: float = 30.0
    """Gimbal pitch range about the mount, ± degrees (used when the scene has the gimbal)."""
    motor_model: bool = True
    """The release's actuator model at every substep (SPEC §1): the servo torque is clipped to the
    motor's peak torque with / against the direction of motion, and joint friction
    Fs·tanh(q̇/0.01) + Fd·q̇ opposes motion. Off: the plain PD clipped to the effort limit."""


@dataclass
class ThrowCfg:
    """Ball launcher (SPEC §3). Distances in m, angles in degrees, times in s."""

    distribution: Literal["frontal", "omni"] = "frontal"
    """Throw distribution: frontal (training and benchmark) or omni (SMP comparison)."""
    standing_fraction: float = 0.2
    """Share of worlds that stay ball-free for the whole episode (standing anchors)."""
    interval: Range = (1.0, 4.0)
    """Delay before the next throw, s, counted from the previous launch (the release re-arms the
    timer at each launch; a ball still live is then taken out of play by the new throw)."""
    up_fraction: float = 0.5
    """Share of UP threats (the rest are DOWN)."""
    radius: Range = (0.075, 0.125)
    """Ball radius drawn per throw."""
    distance: Range = (2.0, 3.0)
    """Frontal: launch distance ahead along the robot's heading."""
    lateral_angle: Range = (-25.0, 25.0)
    """Frontal: bearing of the launch point from the heading."""
    flight_time: Range = (0.58, 0.63)
    """Frontal: planned flight time to the aim point."""
    aim_noise: float = 0.1
    """Standard deviation of the aim point per horizontal axis."""
    velocity_lead: bool = True
    """Lead the aim by the robot's base velocity times the flight time (training)."""
    down_height: Range = (1.5, 2.3)
    """DOWN: launch height (horizontal launch)."""
    down_min_height: float = 0.05
    """DOWN: the flight time is capped at the time to fall to this height."""
    up_height: Range = (0.4, 0.9)
    """UP: launch height."""
    up_aim_height: Range = (0.9, 1.3)
    """UP: arrival height at the aim point."""
    omni_distance: Range = (8.0, 10.0)
    """Omni: launch distance in any bearing."""
    omni_height: Range = (1.5, 2.3)
    """Omni: launch height."""
    omni_speed: Range = (12.0, 15.0)
    """Omni: launch speed."""
    omni_down_aim_height: Range = (0.3, 0.7)
    """Omni: DOWN arrival height (UP uses up_aim_height)."""
    max_flight: float = 1.5
    """A ball is live (any contact with the robot is a hit, also after a bounce) for this long
    after its launch, s; then it is parked."""
    park_offset: tuple[float, float, float] = (0.0, 3.0, 0.1)
    """Where a ball out of play rests: the world's home (spawn point) + this offset, m, world
    frame; the height is raised to the ball's radius so it lies on the floor. Near the robot, as in
    the release: the oracle and critic see the parked ball, and a far one (the old −50 m) made
    the observation normaliser's spread so wide that an in-flight ball moved the input ~0.02 σ."""
    hit_velocity_jump: float = 1.5
    """Fallback hit test: a live ball whose velocity changes by more than this between control
    steps (m/s) without touching the floor has hit the robot (a contact the list missed)."""


@dataclass
class PerceptionCfg:
    """The masked depth camera (SPEC §2, §5). Depths in m."""

    supersample: int = 1
    """Rays per pooled pixel along each axis: 1 renders 16 × 9 directly (the paper's simulator);
    k renders 16k × 9k and pools k × k blocks with a low percentile (a real camera's pooled frame)."""
    pool_percentile: float = 0.1
    """Pooling keeps this quantile of each block (near side), so a ball covering ≥ 10 % of a block
    survives while a single stray pixel of 16 does not."""
    near: float = 0.1
    """Depth clip near plane, m (normalised 0)."""
    far: float = 5.0
    """Depth clip far plane, m (normalised 1, also the value of every non-ball pixel)."""
    frame_offsets: tuple[int, ...] = (0, 3, 8, 18)
    """Stacked frames, control steps ago, newest first."""
    randomize: bool = True
    """Apply the four sim-to-real randomisations below (training); evaluation turns this off."""
    ball_dropout: float = 0.02
    """Probability per frame that the whole ball is missing (a lost track)."""
    pixel_dropout: float = 0.1
    """Probability per ball pixel that it reads empty (ragged masks)."""
    depth_offset: float = 0.15
    """Coherent depth error: one offset per world and frame, uniform in ± this, m, added to every
    ball pixel (a stereo camera's range bias)."""
    depth_jitter: float = 0.03
    """Standard deviation of Gaussian depth noise per ball pixel, m."""
    edge_flicker: float = 0.15
    """Probability per pixel bordering the ball that it flips to the ball's depth."""
    mount_position_noise: float = 0.0
    """Randomised camera, per world and episode (training; with ``randomize``): the camera's
    position on its mount uniform within ± this per axis, m (0: off; e.g. 0.02 for another robot's
    mount)."""
    mount_angle_noise: float = 0.0
    """… its roll, pitch and yaw uniform within ± this, degrees (0: off; e.g. 3)."""
    fovy_noise: float = 0.0
    """… its vertical field of view uniform within ± this fraction of ``sim.camera_fovy`` (0: off;
    e.g. 0.05 for other intrinsics). Renders with rays computed per world (no precomputed rays)."""
    occluders: Literal["collision", "visual"] = "collision"
    """What of the robot hides the ball from the camera: its collision capsules (geom group 3: the
    paper's simulator, and every policy trained here so far) or its visual meshes (group 2: what a
    real camera sees, and what the paper authors' renderer traces). Holds in training and
    evaluation (``pacman-eval --camera-perturb occluders=visual`` evaluates under the other)."""
    occluder_swap_fraction: float = 0.0
    """Randomised occluders, per world and episode (training; with ``randomize``): this share of
    worlds traces the other set of ``occluders`` (0: off). The camera then renders twice a step."""
    clutter_fraction: float = 0.6
    """Share of worlds whose frames carry clutter (false segments) for the episode (SPEC §5)."""
    clutter_blobs: int = 3
    """Clutter blobs a cluttered world may have (each present with ``clutter_chance``)."""
    clutter_chance: float = 0.5
    """Probability that each of a cluttered world's blobs is present."""
    clutter_half_size: Range = (0.04, 0.12)
    """A blob's half-height and half-width (each drawn apart) as a fraction of the frame's
    height and width; its centre is uniform over the frame (the centre lane too)."""
    clutter_depth: Range = (0.59, 4.51)
    """A blob's depth, m (normalised 0.1–0.9 of the near–far span)."""
    clutter_lateral_walk: float = 0.1
    """Each control step a blob moves across the view by a Gaussian step of this σ per image axis,
    in metres at its depth (mapped to pixels through its depth and the field of view), as a
    world-fixed object does when the robot moves, m."""
    clutter_lateral_bound: float = 1.0
    """… and stays within ± this of where it appeared, m."""
    clutter_depth_walk: float = 0.03
    """Each control step a blob's depth moves by a Gaussian step of this σ, m …"""
    clutter_depth_bound: float = 0.2
    """… and stays within ± this of its first depth, m (a wobble, never a looming collapse)."""


@dataclass
class EstimatorCfg:
    """The ball-state estimator (``estimator.py``): the ball's centre from masked depth, a Kalman
    filter on a ballistic model, track start and loss. One set of parameters for the benchmark's
    batched env and for the deploy loop (N = 1). Depths in m, times in control frames unless said."""

    ball_radius: float = 0.1
    """Nominal ball radius used to place the centre behind the visible surface, m. The middle of
    the throws' U[0.075, 0.125]: at most 2.5 cm off along the ray (1.4 cm RMS). Not estimated from
    the mask: at 64 × 36 a ball at 2–3 m covers 2–4 pixels across, which pins its radius only to
    about ± 30 %, worse than the nominal value."""
    near: float = 0.1
    """Pixels with a planar depth below this read as no return (``normalize_depth``'s rule), m."""
    far: float = 5.0
    """Pixels at or beyond this planar depth are not ball (the masked image's empty value), m."""
    outlier_gate: float = 0.25
    """A mask pixel whose range along its ray differs from the median range by more than this is an
    outlier (a flying pixel, a mask bleeding onto the background), m. A sphere's visible surface
    spans at most its radius in range; the depth jitter adds a few cm."""
    cut_noise: float = 0.1
    """Added across the ray to the measurement noise of a ball whose pixels reach the image's edge
    (partly out of view: the visible part's axis is off the centre by up to a radius), standard
    deviation, m. Such frames still start a track (a ball enters the view at its edge) but weigh
    little once it runs."""
    min_pixels: int = 2
    """Inlier pixels needed for a measurement (fewer: this frame measures nothing)."""
    depth_offset: float = 0.15
    """Measurement noise: half-width of the coherent planar-depth offset, uniform, one per frame
    (``PerceptionCfg.depth_offset``, SPEC §7): variance offset² / 3 along the optical axis, m."""
    depth_jitter: float = 0.03
    """Measurement noise: per-pixel Gaussian depth noise (``PerceptionCfg.depth_jitter``), m; it
    averages over the inlier pixels."""
    bearing_noise: float = 0.5
    """Measurement noise across the ray: standard deviation of the centre's bearing, in pixels of
    the input image. One frame's error is 0.15–0.3 px (the silhouette's pixel sampling, ragged
    dropout, edge flicker) but it is correlated from frame to frame (a slow ball keeps its
    sampling pattern); 0.5 px makes the filter's covariance consistent with its errors (NEES ≈ 6
    on the test parabola, tests/test_estimator.py)."""
    accel_noise: float = 0.5
    """Process noise: white acceleration of standard deviation this, m/s², on each axis (what the
    ballistic model leaves out: drag when ``drag`` is 0, spin, a brush against the robot)."""
    init_vel_std: float = 10.0
    """Standard deviation of the velocity at track start, m/s (a throw's speed is 4–15 m/s)."""
    gravity: float = 9.81
    """Gravitational acceleration, m/s² (the simulator's)."""
    drag: float = 0.0
    """Quadratic air drag a = −k‖v‖v, k in 1/m; 0 (off) matches the simulator, which has no air.
    A 0.136 kg foam ball of radius 0.1 m has k = ½ ρ C_d A / m ≈ 0.065 1/m."""
    floor_height: float = 0.0
    """Height of the floor in the world frame the camera pose is given in, m."""
    restitution: float = 0.1
    """Floor bounce: vertical speed kept (sign flipped). The simulator's foam ball barely bounces
    (≈ 0.06 measured) and then rolls."""
    bounce_friction: float = 0.6
    """Floor bounce: horizontal speed kept (the simulator's ball keeps ≈ 0.58 and rolls on)."""
    bounce_vel_std: float = 1.0
    """Floor bounce: velocity standard deviation added at the bounce (the model of the bounce is
    rough, so the filter re-learns the velocity from the next frames), m/s."""
    bounce_min_speed: float = 0.5
    """A predicted crossing of the floor faster than this is a bounce; slower, the ball rolls, m/s."""
    gate: float = 4.0
    """Gating distance: a measurement farther than this many standard deviations (Mahalanobis, of
    the innovation) from the prediction is not used; σ."""
    min_frames: int = 3
    """A track is valid after this many accepted measurements (track start)."""
    max_missed: int = 10
    """A track is dropped after this many frames in a row without an accepted measurement (track
    loss; the prediction coasts and stays valid meanwhile). 0.2 s at 50 Hz: a frontal throw leaves
    the head camera's view (below or beside it) for its last ≈ 0.15 s before it reaches the robot."""
    max_rejected: int = 3
    """After this many gated-out measurements in a row the track restarts from the measurement (the
    ball changed course: a hit, an unmodelled bounce)."""
    supersample: int = 4
    """Benchmark env: the estimator's input is the head camera rendered at 16k × 9k (k = this), one
    ray per pixel, before any pooling (64 × 36, the deploy MuJoCo robot's camera)."""
    input_noise: bool = True
    """Benchmark env: corrupt the estimator's input with the training's depth noise (the knobs of
    ``env.camera``: ball and pixel dropout, depth offset and jitter, edge flicker), also where the
    evaluation turns the policy camera's randomisation off."""


@dataclass
class TrackerCfg:
    """The tracker-aimed gimbal (``env.gimbal_aim=tracker``; the aim rule is
    ``contract.GimbalTracker``): the gimbal pitch from the ball-state estimate of the gimbal
    camera's own masked depth, as the robot would aim it. Angles in degrees, times in s."""

    max_rate: float = 360.0
    """Rate limit of the pitch command, deg/s (7.2° per 50 Hz step): what a small camera gimbal's
    servo follows; the scene's gimbal servo (20 Hz, critically damped) settles within a step."""
    lead_time: float = 0.04
    """The aim point is the estimate led by this much of its velocity, s: the command acts after
    the frame it comes from (one control step) and the servo lags it (about one more)."""
    hold_time: float = 0.2
    """Without a track to follow the last command is held this long (a track that coasts out of
    view or drops for a few frames), then the command returns to the nominal pitch (0: the
    mount's 20°) at ``max_rate``, so the next throw starts there; 0 returns at once."""
    min_closing_speed: float = 1.0
    """A valid track is followed only while the ball closes on the camera faster than this, m/s
    (a thrown ball at 4–15 m/s): one that has passed the robot or bounced off it is let go."""
    min_height: float = 0.25
    """… and only while its centre is this high above the floor (``env.estimator.floor_height``),
    m: a ball lying or rolling on the floor (radius ≤ 0.125 m, the estimate's height a few cm off)
    is not a throw. With both gates the gimbal is back at its nominal pitch between throws."""


@dataclass
class BarrierCfg:
    """Link-CBF and Joint-CBF parameters (SPEC §6)."""

    margin: float = 0.05
    """Added to every collision radius to make a link's effective radius, m."""
    point_spacing: float = 1.0
    """Largest gap between the spheres that cover a capsule, in units of their effective radius."""
    min_ball_speed: float = 0.5
    """Below this horizontal ball speed (m/s) a ball is not a threat and every barrier is off
    (the release's gate)."""
    sensing_range: float = 4.0
    """Joint-CBF: a ball farther than this from the pelvis is not yet a threat, m."""
    link_alpha: float = 1.0
    """Link-CBF class-K gain α, 1/s."""
    link_clip: float = 2.0
    """Link-CBF clip c: r_clear ∈ [−c, 0]."""
    joint_alpha: float = 1.5
    """Joint-CBF class-K gain α on the squared barrier, 1/s (the release's)."""
    buffer: float = 0.25
    """Joint-CBF d_buf added to the contact distance, m (the release's)."""
    urgency_max: float = 2.0
    """Joint-CBF urgency margin δ_max, m²/s (the release's)."""
    urgency_time: float = 0.4
    """Joint-CBF T_alert, s: δ grows from 0 at this time-to-contact to δ_max at contact (the
    release's)."""
    filter_in_training: bool = True
    """joint_cbf cells execute the projected target q + v*·Δt while training, as the release does
    (the benchmark evaluates the policy without it as ``joint_cbf`` and with it as ``+filter``)."""
    safe_distance: float = 0.1
    """Joint-CBF buffer cost d_safe on the linear clearance, m."""


@dataclass
class RewardCfg:
    """Reward weights (SPEC §7). Each task term is multiplied by its weight and by the control
    step; the AMP style term is not (``train.amp.task_share`` mixes the two)."""

    distance_to_core: float = 1.0
    link_cbf: float = 0.27
    joint_cbf_correction: float = 0.1
    joint_cbf_buffer: float = 1.0
    amp_style: float = 0.5
    """Weight of the style reward max(0, 1 − ¼(D − 1)²), per step (not × dt)."""
    station_hold: float = 0.3
    stillness_when_safe: float = 0.5
    action_rate_when_safe: float = -0.05
    base_height: float = 0.0
    """Off, as in the release (its final reward set drops root-height tracking); the walk policy
    keeps it."""
    track_lin_vel: float = 0.5
    """Walk-home worlds: exp(−‖v_cmd,xy − v_xy‖²) (body frame)."""
    track_ang_vel: float = 0.5
    """Walk-home worlds: exp(−(ω_cmd,z − ω_z)² / π²)."""
    angular_stability: float = 0.5
    fall: float = -200.0
    joint_acceleration: float = -2.5e-7
    joint_limit: float = -10.0
    action_rate: float = -0.01
    foot_slip: float = -0.25
    """Σ over feet in contact of ‖v_foot,xy‖², only where ‖command‖ > ``foot_slip_command``."""
    self_collision: float = -0.1
    station_sigma: float = 1.5
    """Station hold length scale, m."""
    base_height_sigma: float = 0.3
    """Base height length scale, m."""
    self_collision_force: float = 10.0
    """A self-contact counts when its normal force exceeds this, N."""
    soft_joint_limit: float = 0.9
    """Joint-limit penalty starts at this fraction of each joint's range about its centre."""
    foot_slip_command: float = 0.1
    """Foot slip is penalised only where the command's norm exceeds this (walking home)."""


@dataclass
class HomeCfg:
    """The world mix of the release (SPEC §7): of the thrown-at worlds, this share has a home
    and a P-controller twist command that walks the robot back after each displacement; the
    others (and the ball-free worlds) keep a zero command."""

    fraction: float = 0.5
    """Share of the thrown-at worlds that walk home (the release: half)."""
    kp: float = 1.5
    """Proportional gain on the position error (1/s) and on the heading error (1/s)."""
    max_lin_vel: float = 1.3
    """Linear command norm limit, m/s."""
    max_ang_vel: float = 1.5
    """Yaw-rate command limit, rad/s."""


@dataclass
class HandoverCfg:
    """Hand-over worlds: training for the paper's deployment protocol (SPEC §10). In this share of
    the thrown-at worlds a frozen walk policy keeps the robot between throws, walking it home under
    the deploy loop's go-to command (``switch.goto_command``) and holding it there, for
    ``env.throws.interval`` before each throw (from the episode's start, or the end of the last
    trial window); the policy in training
    acts from the step after each launch for the trial window (2.4 s), then hands back. So it meets
    every throw as on the robot: its history holds the walk policy's actions and stance. The steps
    the walk policy acted are left out of PPO's policy gradient (``extras["policy_acted"]``); DAgger
    labels them too. ``pacman-eval`` turns the worlds off."""

    fraction: float = 0.0
    """Share of the thrown-at worlds that are hand-over worlds (0: none, the paper's recipe)."""
    walk_policy: tuple[str, ...] = ()
    """The frozen walk policies: exports of configs/walk.yaml (``policies/walk``, a run directory
    or its ``export/``), one or a list (a pool: each hand-over episode draws one of them
    uniformly, so the policy meets the stances and action histories of several walk policies);
    needed when ``fraction`` > 0. Keep the walk policy you evaluate with out of it."""
    wander_fraction: float = 0.0
    """Share of the hand-over episodes in which the walk policy walks on random velocity commands
    (``env.walk``'s ranges, a new one every ``env.walk.resample_time``) instead of going home and
    holding there: the throw then comes mid-gait, at a random command, stance and gait phase (the
    station of such a world moves to where each throw finds the robot)."""


@dataclass
class WalkingCfg:
    """Walking-dodge worlds (``configs/link_cbf_state_walking.yaml``): the robot walks on velocity
    commands when the ball comes, and one policy both walks and dodges. In this share of the
    thrown-at worlds the command of the observation is a random velocity command (``env.walk``'s
    ranges, a new one every ``env.walk.resample_time``), given throughout, throws included; the
    policy is rewarded for tracking it (``env.walk``'s tracking weights and length scale) outside
    the trial windows, and by the dodge terms (distance to core, the barrier rows) inside them; the
    rows that ask a robot to stand at its station (station hold, stillness and action rate when
    safe) are off in these worlds. The throws lead the walking robot (``env.throws``)."""

    fraction: float = 0.0
    """Share of the thrown-at worlds that walk on commands (0: none, the paper's recipe)."""


@dataclass
class RandomizationCfg:
    """Training-time physics and sensor randomisation (SPEC §7); ``pacman-eval`` turns it off."""

    enabled: bool = True
    """Apply every knob below (the depth camera's own knobs are ``env.camera.randomize``)."""
    push_interval: Range = (1.0, 3.0)
    """Time between pushes, s."""
    push_lin_vel: tuple[float, float, float] = (1.0, 0.5, 0.4)
    """Push: uniform velocity change of the pelvis within ± these, m/s (x, y, z world frame)."""
    push_ang_vel: tuple[float, float, float] = (0.52, 0.52, 0.78)
    """Push: uniform angular velocity change within ± these, rad/s (roll, pitch, yaw, world frame)."""
    foot_friction: Range = (0.3, 1.2)
    """Sliding friction of the foot soles, drawn per world at reset."""
    encoder_bias: float = 0.015
    """Constant joint-angle reading error per world and joint, uniform in ± this, rad."""
    torso_com_offset: tuple[float, float, float] = (0.025, 0.025, 0.03)
    """Torso centre-of-mass offset per world, uniform in ± these, m (x, y, z torso frame)."""
    noise_ang_vel: float = 0.2
    """Observation noise (uniform ±) on the gyro, rad/s."""
    noise_gravity: float = 0.05
    """Observation noise (uniform ±) on the projected gravity."""
    noise_joint_pos: float = 0.01
    """Observation noise (uniform ±) on the joint angles, rad."""
    noise_joint_vel: float = 0.5
    """Observation noise (uniform ±) on the joint velocities, rad/s."""


@dataclass
class WalkCfg:
    """Velocity-command tracking for the walk policy (deployment regime's go-to controller)."""

    lin_vel_x: Range = (-0.5, 1.0)
    """Forward command range, m/s."""
    lin_vel_y: Range = (-0.5, 0.5)
    """Lateral command range, m/s."""
    ang_vel_z: Range = (-1.0, 1.0)
    """Yaw-rate command range, rad/s."""
    resample_time: Range = (3.0, 8.0)
    """A new command is drawn after this long, s."""
    still_fraction: float = 0.15
    """Share of commands that are zero (stand still)."""
    tracking_sigma: float = 0.25
    """Length scale of the tracking rewards ((m/s)² and (rad/s)²)."""
    track_lin_vel: float = 1.0
    """Weight of exp(−‖v*_xy − v_xy‖²/σ)."""
    track_ang_vel: float = 0.5
    """Weight of exp(−(ω*_z − ω_z)²/σ)."""


@dataclass
class EnvCfg:
    """The dodge environment (SPEC §4, §5)."""

    num_envs: int = 8192
    """Parallel worlds."""
    episode_length_s: float = 20.0
    """Episode time-out, s."""
    task: Literal["dodge", "walk"] = "dodge"
    """dodge: DodgeEnv; walk: WalkEnv (velocity-command locomotion for the deployment regime)."""
    perception: Literal["state", "fixed_camera", "gimbal", "none"] = "state"
    """What the actor sees of the ball: ground-truth state, the masked depth camera, or nothing (walk)."""
    barrier: Literal["none", "link_cbf", "joint_cbf", "joint_cbf_filter"] = field(
        default="none", metadata={"evaluation_only": {
            "joint_cbf_filter": "train joint_cbf, evaluate it with pacman-eval --barrier-filter"}})
    """Barrier mode: none; link_cbf (Link-CBF reward); joint_cbf (Joint-CBF shaping, the policy's
    target is executed); joint_cbf_filter (EVALUATION ONLY: executes the Joint-CBF projection
    q + v*·Δt of the policy's target, computed from the ball state of ``ball_source``)."""
    ball_source: Literal["truth", "estimator"] = "truth"
    """What the state-oracle observation and the +filter's projection read of the ball: the
    simulator's ground truth (the paper's protocol), or ``estimator``: the estimate of
    ``estimator.py`` from the env's own head camera (``env.estimator``: its supersampled masked
    depth with the training's depth noise), as the robot would have it; where it has no valid
    track the oracle sees the parked ball and the projection is off. In training too (a state
    cell trained on the estimate, ``configs/link_cbf_state_est.yaml``): only the actor's ball
    terms read it; the critic's privileged ball, the rewards, the barriers' training terms (the
    Link-CBF row, the joint_cbf cells' shaping and executed projection), the hits and the
    launcher keep the truth."""
    estimator: EstimatorCfg = field(default_factory=EstimatorCfg)
    gimbal_aim: Literal["oracle", "tracker"] = "oracle"
    """Gimbal perception: what points the gimbal. ``oracle`` (the paper's): the true ball while a
    throw is in flight (``contract.gimbal_target``). ``tracker``: the estimate of ``estimator.py``
    from the gimbal camera's own masked depth (rendered at ``env.estimator.supersample`` × (16 × 9),
    with the training's depth noise where ``env.estimator.input_noise``), aimed by
    ``contract.GimbalTracker`` (``env.tracker``), as the robot would. The policy's observation is
    the same either way."""
    tracker: TrackerCfg = field(default_factory=TrackerCfg)
    history: int = 4
    """Frames of proprioceptive history (term-major)."""
    base_height_target: float = 0.76
    """Desired pelvis height for the base-height reward, m."""
    reset_joint_noise: float = 0.05
    """Uniform noise on the joint angles at reset, ± rad."""
    reset_yaw: bool = True
    """Draw the initial heading uniformly (throws are relative to the heading)."""
    motion_dir: str = ""
    """Folder of .npz reference clips (reference-state init and the AMP prior); empty = the
    project's motions/."""
    reference_init: float = 0.5
    """Share of resets that start from a random frame of the motion clips (pose, root height and
    velocities; heading drawn as above); the rest start from the default stand. The release
    starts every reset from a clip frame; half stay on the default stand here because every
    benchmark trial starts there."""
    fall_tilt: float = 80.0
    """Fall: pelvis tilt from upright beyond this, degrees."""
    fall_height: float = 0.45
    """Fall: pelvis below this height at any instant, m."""
    collapse_height: float = 0.55
    """Fall: pelvis below this height for longer than collapse_time, m."""
    collapse_time: float = 0.3
    """Fall: sustained-collapse duration, s."""
    throws: ThrowCfg = field(default_factory=ThrowCfg)
    camera: PerceptionCfg = field(default_factory=PerceptionCfg)
    barriers: BarrierCfg = field(default_factory=BarrierCfg)
    rewards: RewardCfg = field(default_factory=RewardCfg)
    home: HomeCfg = field(default_factory=HomeCfg)
    handover: HandoverCfg = field(default_factory=HandoverCfg)
    walking: WalkingCfg = field(default_factory=WalkingCfg)
    randomization: RandomizationCfg = field(default_factory=RandomizationCfg)
    walk: WalkCfg = field(default_factory=WalkCfg)


@dataclass
class PPOCfg:
    """PPO (rsl-rl-lib's, SPEC §8): the paper's learner."""

    num_steps_per_env: int = 24
    """Control steps per world per iteration (the release's)."""
    learning_rate: float = 1e-3
    """Adam step size, adapted to ``desired_kl`` (rsl-rl's adaptive schedule)."""
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    clip_param: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    entropy_coef: float = 0.005
    desired_kl: float = 0.01
    max_grad_norm: float = 1.0
    init_noise_std: float = 1.0
    """Initial action standard deviation of the Gaussian policy."""
    min_action_std: float = 0.05
    """Floor of the policy's action standard deviation (the release's)."""
    critic_warmup_iterations: int = 0
    """A new run's first iterations in which only the critic learns (no policy gradient, no
    entropy bonus): for an actor warm-started from an export (``train.init_actor``), whose fresh
    critic would steer its first updates at random. Not counted again on ``--resume``."""


@dataclass
class SACCfg:
    """Soft actor-critic (rsl-rl-lib 6.1's ``SAC``, FlashSAC-style; SPEC §12). Each default says
    where it comes from: "library" is rsl-rl-lib 6.1's own default, "FastSAC" the published G1
    setting of arXiv 2512.01996."""

    num_steps_per_env: int = 4
    """Control steps per world between two updates (ours: a SAC iteration; the policy acts with
    weights at most this many steps old, and logging runs once per iteration)."""
    updates_per_step: int = 8
    """Gradient steps per collected control step (FastSAC: 8 critic updates per env step); an
    iteration runs ``updates_per_step · num_steps_per_env`` of them (the library's ``num_updates``)."""
    batch_size: int = 4096
    """Transitions per gradient step (library 2048, FastSAC 8192; ours between them: with 8192
    worlds every collected transition is replayed about 4 times)."""
    replay_per_world: int = 256
    """Replay capacity per world, in transitions (FastSAC keeps 1024 per world at 4096 worlds;
    ours fits 8192 camera worlds with their AMP features in 27 GB of an H100; the memory is
    printed at start)."""
    num_return_steps: int = 3
    """n of the n-step returns (library): carries a hit's lost future back to the reaction."""
    gamma: float = 0.98
    """Discount per control step (library; a 1 s horizon at 50 Hz, about one throw's flight and
    recovery)."""
    tau: float = 0.01
    """Target-critic interpolation per update (library)."""
    actor_update_interval: int = 2
    """Update the actor and temperature every this many critic updates (library)."""
    num_warmup_transitions: int = 100_000
    """Uniformly random actions until the replay holds this many transitions (library; 13
    control steps at 8192 worlds)."""
    actor_learning_rate: float = 3e-4
    """Actor step size (library)."""
    critic_learning_rate: float = 3e-4
    """Critic step size (library)."""
    alpha_learning_rate: float = 3e-4
    """Temperature step size (library)."""
    max_grad_norm: float = 0.0
    """Gradient-norm clip of actor and critics; 0: none (library)."""
    weight_decay: float = 0.0
    """Adam weight decay of actor and critics (library)."""
    num_critics: int = 2
    """Critic ensemble size; targets use the lowest (library)."""
    init_alpha: float = 0.01
    """Initial entropy temperature (library)."""
    target_entropy_std: float = 0.15
    """Target entropy as that of a Gaussian with this std per action, before squashing (library)."""
    critic_loss: Literal["categorical", "mse"] = "categorical"
    """Categorical (distributional) critics, or scalar ones with an MSE loss (library: categorical)."""
    num_bins: int = 101
    """Bins of the categorical critics (library)."""
    value_range: tuple[float, float] = (-5.0, 5.0)
    """Support of the categorical critics, in normalised return (library)."""
    reward_normalization: bool = True
    """Scale rewards by the running std of the discounted return (library)."""
    max_return: float = 5.0
    """Reward normalisation keeps the largest seen |return| within this (library)."""
    exploration: Literal["held", "gaussian"] = "held"
    """Exploration noise: "held" repeats each draw for a random number of steps (temporally
    correlated, library), "gaussian" draws it every step."""
    noise_repeat_exponent: float = 2.0
    """Held noise: P(k steps) ∝ k^-exponent (library)."""
    max_noise_repeat_steps: int = 16
    """Held noise: at most this many steps per draw (library)."""
    action_bound: float = 1.0
    """The squashed actions span ± this times each joint's reach (the distance from the default
    pose to its farther limit, over the action scale), as FastSAC bounds its G1 actions."""
    network: Literal["mlp", "residual"] = "mlp"
    """Actor and critic networks: ``train.actor_hidden_dims`` / ``critic_hidden_dims`` MLPs with
    observation normalisation, or the library's batch-normalised residual network (FlashSAC)
    of width ``residual_width``."""
    residual_width: int = 256
    """Width of the residual networks (library)."""
    mixed_precision: bool = False
    """bf16 autocast of the updates on CUDA (library: off)."""
    cuda_graph: bool = True
    """Capture acting, storing and each iteration's updates as CUDA graphs (CUDA only; ignored on
    the CPU). The library's default is off; on a GPU the updates are launch-bound without it."""
    symmetry: bool = False
    """Augment every sampled batch with its left-right mirror image (``rl/symmetry.py``)."""


@dataclass
class AMPCfg:
    """The adversarial motion prior (SPEC §5, §7, §8), for either learner."""

    enabled: bool = True
    """Add the AMP style reward (needs motion clips). Not used when distilling. ``train.amp=false``
    is short for ``train.amp.enabled=false``."""
    task_share: float = 0.5
    """Per-step reward = share · r_task + (1 − share) · amp_style · style (the release: 0.5 ·
    r_task + 0.5 · (0.5 · style)); the style term is not multiplied by dt, so it is most of the
    return and pulls the policy toward the clips' repertoire."""
    learning_rate: float = 1e-4
    """Adam step size of the discriminator."""
    hidden_dims: tuple[int, ...] = (1024, 512, 256)
    """Discriminator trunk (the release's)."""
    weight_decay: tuple[float, float] = (1e-3, 1e-2)
    """Discriminator weight decay of the trunk and of the output layer (the release's)."""
    grad_penalty: float = 10.0
    """Gradient penalty on expert samples."""
    replay_size: int = 200000
    """PPO: policy (s, s') pairs kept for the discriminator (SAC samples them from its replay)."""
    pairs_per_step: float = 0.25
    """Policy pairs (and as many expert pairs) the discriminator trains on per iteration, per
    world and collected control step: 6 per world in a 24-step PPO iteration, 49 152 at 8192
    worlds (the release's ~49 k); a 4-step SAC iteration trains it on a sixth of that, so the
    discriminator sees the same pairs per collected step under either learner."""
    num_batches: int = 4
    """Discriminator steps per iteration (the pairs split into this many batches)."""
    max_grad_norm: float = 1.0
    """Clip of the discriminator's gradient norm (PPO's clip, which it shared before)."""


@dataclass
class DistillCfg:
    """DAgger distillation of a state-oracle teacher into a perception student (``rl/distill.py``)."""

    teacher: str = ""
    """Distil instead of RL: a state-oracle teacher of the same barrier mode (``policies/<cell>``,
    a run directory or an export folder) that the perception student imitates by DAgger;
    empty: RL from scratch (``train.algorithm``), the paper's protocol."""
    num_steps_per_env: int = 24
    """Control steps per world per iteration."""
    mix_iterations: int = 100
    """The teacher's action is executed with a probability that decays linearly from 1 to 0 over
    this many iterations; the student acts alone from then on."""
    dataset_size: int = 262144
    """States kept in the aggregated dataset (student observation, teacher action), the most recent
    first out: DAgger trains on what the student visited over many rollouts, relabelled by the
    teacher, not on the last rollout alone. The default keeps 170 iterations of 64 CPU worlds (24
    steps each; 0.5 GB in fp16 for a camera cell) or 2.7 of 4096 GPU worlds."""
    batch_size: int = 1024
    """States per gradient step, drawn uniformly from the whole dataset (across rollouts)."""
    reuse: float = 4.0
    """Gradient steps per iteration: this many times the iteration's new states, in batches, so
    the same default gives 6 steps at 64 CPU worlds and 384 at 4096 GPU worlds (at 24 steps each)."""
    learning_rate: float = 1e-3
    """Adam step size of the student at the start."""
    final_learning_rate: float = 1e-4
    """Step size the cosine schedule reaches after ``decay_iterations`` and keeps."""
    decay_iterations: int = 2500
    """Iterations over which the step size decays (about 130 minutes of 64 worlds on 2 CPU cores at
    the measured 3.2 s per iteration: a 100-minute CPU run ends near 3e-4)."""
    max_grad_norm: float = 1.0


@dataclass
class TrainCfg:
    """Training: the learner and what every learner shares (budget, checkpoints, networks)."""

    algorithm: Literal["ppo", "sac"] = "ppo"
    """The RL learner: PPO (on-policy, the paper's) or SAC (off-policy, more learning per
    sample and per GPU-minute). Ignored when ``distill.teacher`` is set."""
    max_iterations: int = 20000
    """Iterations (the paper's PPO budget)."""
    max_minutes: float = 0.0
    """Wall-clock budget of one ``pacman-train`` invocation, counted from its start (env build and
    kernel compilation included): stop and save after the iteration that crosses it (every process
    stops at the same iteration); 0 = no limit, ``max_iterations`` alone decides."""
    save_interval: int = 100
    """Write a checkpoint (and its export, and the compact ``resume.pt``) every this many iterations."""
    keep_checkpoints: int = 2
    """``model_<n>.pt`` checkpoints (with their ``export/model_<n>/``) a run directory keeps: the
    newest this many, older ones deleted as new ones are written; ``latest.pt`` (a link to the
    newest), ``resume.pt`` and ``export/`` stay too. 0 keeps every one (a PPO camera cell's full
    checkpoint is 31 MB: every 100 iterations of a 20 000-iteration run would be 6 GB)."""
    actor_hidden_dims: tuple[int, ...] = (512, 256, 128)
    actor_network: Literal["mlp", "conv"] = "mlp"
    """A camera policy's network (PPO's actor, the DAgger student): ``mlp`` over the whole
    observation (the paper's), or ``conv``: the depth frames through a small convolutional encoder
    (``rl/models.py``; ``conv_channels``, ``conv_latent``) beside the normalised proprioception."""
    conv_channels: tuple[int, ...] = (16, 32)
    """``conv``: output channels of the 3 × 3 convolutions (the first stride 1, then stride 2)."""
    conv_latent: int = 128
    """``conv``: size of the depth encoder's output."""
    critic_hidden_dims: tuple[int, ...] = (512, 256, 128)
    activation: str = "elu"
    random_episode_start: bool = True
    """Start every world's first episode at a random fraction of its length, so that time-outs
    (and the resets after them) do not come in step across worlds."""
    init_actor: str = ""
    """A new run's actor starts from this export's weights (``policies/<cell>``, a run directory or
    its ``export/``): its normaliser and MLP, input by input where the two layouts share a term
    (a walk policy can start from a dodge policy's proprioception; inputs it lacks start at zero
    weight); the critic and the action noise (``ppo.init_noise_std``) start afresh. Empty: from
    scratch. Ignored on ``--resume``."""
    ppo: PPOCfg = field(default_factory=PPOCfg)
    sac: SACCfg = field(default_factory=SACCfg)
    amp: AMPCfg = field(default_factory=AMPCfg)
    distill: DistillCfg = field(default_factory=DistillCfg)

    @property
    def learner(self) -> str:
        """The learner that runs: "dagger" when a teacher is set, else ``algorithm``."""
        return "dagger" if self.distill.teacher else self.algorithm

    @property
    def num_steps_per_env(self) -> int:
        """Control steps per world per iteration of the learner that runs."""
        return {"ppo": self.ppo, "sac": self.sac, "dagger": self.distill}[self.learner].num_steps_per_env


MOVED_KEYS = {
    **{f"train.{k}": f"train.ppo.{k}" for k in ("learning_rate", "num_learning_epochs", "num_mini_batches",
                                                 "clip_param", "gamma", "lam", "entropy_coef", "desired_kl",
                                                 "max_grad_norm", "init_noise_std", "min_action_std")},
    "train.num_steps_per_env": "train.ppo.num_steps_per_env (or train.sac. / train.distill.)",
    "train.motion_dir": "env.motion_dir",
    "train.teacher": "train.distill.teacher",
    "train.teacher_mix_iterations": "train.distill.mix_iterations",
    "train.distill_epochs": "train.distill.reuse (gradient steps per iteration: reuse × new states / batch_size)",
    "train.distill.epochs": "train.distill.reuse (gradient steps per iteration: reuse × new states / batch_size)",
    "train.distill_learning_rate": "train.distill.learning_rate",
    **{f"train.amp_{k}": f"train.amp.{k}" for k in ("task_share", "learning_rate", "hidden_dims", "weight_decay",
                                                     "grad_penalty", "replay_size", "num_batches")},
    "train.amp_pairs_per_env": "train.amp.pairs_per_step (pairs_per_env / 24)",
    "env.camera.clutter_size": "env.camera.clutter_half_size (fractions of the frame; the clutter of SPEC §5: up "
                               "to env.camera.clutter_blobs blobs that wobble)",
}
"""Keys of the flat ``train`` section before the learners got their own sections (rsl-rl 6.1):
an old key stops with one line naming its new place."""


@dataclass
class Config:
    """A whole run."""

    device: Literal["auto", "cuda", "cpu"] = "auto"
    """Where the worlds run: auto picks cuda when present."""
    seed: int = 0
    """Seed of every random stream of the run."""
    sim: SimCfg = field(default_factory=SimCfg)
    env: EnvCfg = field(default_factory=EnvCfg)
    train: TrainCfg = field(default_factory=TrainCfg)


# --------------------------------------------------------------------------------------------
# loading


def resolve_config_path(name: str | Path) -> Path:
    """A path as given if it exists, else a bare name looked up in the project's ``configs/``."""
    path = Path(name)
    if path.is_file():
        return path
    for candidate in (CONFIG_DIR / path, CONFIG_DIR / f"{path}.yaml"):
        if candidate.is_file():
            return candidate
    raise ConfigError(f"config file not found: {name} (looked in . and {CONFIG_DIR})")


def _read_yaml(path: Path, seen: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: 'defaults' chain loops back to itself")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except UnicodeDecodeError as err:  # a checkpoint, an export, an image ... given as a config
        raise ConfigError(f"{path}: not a YAML config (a binary file: byte {err.start} is not UTF-8 text)") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read it ({err.strerror or type(err).__name__})") from None
    except yaml.YAMLError as err:
        line = getattr(getattr(err, "problem_mark", None), "line", None)
        where = f" line {line + 1}" if line is not None else ""
        problem = str(getattr(err, "problem", None) or err).strip().splitlines()[0]
        raise ConfigError(f"{path}{where}: not valid YAML ({problem})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(raw).__name__}")
    parent = raw.pop("defaults", None)
    if parent is None:
        return raw
    if not isinstance(parent, str):
        raise ConfigError(f"{path}: 'defaults' must be a file name")
    parent_path = path.parent / parent
    if not parent_path.is_file():
        raise ConfigError(f"{path}: defaults file not found: {parent_path}")
    return _merge(_read_yaml(parent_path, (*seen, path)), raw)


def _enabled_shorthand(value):
    """``section: true/false`` stands for ``section: {enabled: true/false}`` where a mapping meets it."""
    return {"enabled": value} if isinstance(value, bool) else value


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        mine = out.get(key)
        if isinstance(value, dict) or isinstance(mine, dict):
            value, mine = _enabled_shorthand(value), _enabled_shorthand(mine)
        if isinstance(value, dict) and isinstance(mine, dict):
            out[key] = _merge(mine, value)
        else:
            out[key] = value
    return out


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value, e.g. env.num_envs=64")
    key, _, text = item.partition("=")
    try:
        value = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        value = text
    return key.strip().split("."), value


def _type_name(tp: Any, evaluation_only: dict | None = None) -> str:
    if typing.get_origin(tp) is Literal:
        only = evaluation_only or {}
        shown = "one of " + "|".join(str(v) for v in typing.get_args(tp) if v not in only)
        return shown + "".join(f" ({v} is evaluation-only: {how})" for v, how in only.items())
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {args[0].__name__}"
        return "a pair [low, high]"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str, source: str, evaluation_only: dict | None = None) -> Any:
    origin = typing.get_origin(tp)
    bad = ConfigError(f"{source}: {key}: expected {_type_name(tp, evaluation_only)}, got {type(value).__name__} "
                      f"{value!r}")
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise bad
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if tp == tuple[str, ...] and isinstance(value, str):  # a list of names: one name stands for itself
            return (value,) if value else ()
        if not isinstance(value, (list, tuple)):
            raise bad
        if len(args) == 2 and args[1] is Ellipsis:  # tuple[T, ...]
            return tuple(_coerce(v, args[0], key, source) for v in value)
        if len(value) != len(args):
            raise bad
        return tuple(_coerce(v, a, key, source) for v, a in zip(value, args))
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-6" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    if isinstance(tp, (type, types.GenericAlias)) and not isinstance(value, tp):
        raise bad
    return value


def _build(cls: type, data: dict, prefix: str, source_of):
    """``cls`` from the mapping ``data``; ``source_of(dotted_key)`` names where a bad key came from."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in fields:
            if dotted in MOVED_KEYS:
                raise ConfigError(f"{source_of(dotted)}: '{dotted}' has moved to {MOVED_KEYS[dotted]}")
            raise ConfigError(f"{source_of(dotted)}: unknown key '{dotted}' (valid: {', '.join(sorted(fields))})")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            if isinstance(value, bool) and "enabled" in {f.name for f in dataclasses.fields(tp)}:
                value = _enabled_shorthand(value)
            if not isinstance(value, dict):
                raise ConfigError(f"{source_of(dotted)}: {dotted}: expected a mapping of {tp.__name__} fields")
            kwargs[key] = _build(tp, value, f"{dotted}.", source_of)
        else:
            kwargs[key] = _coerce(value, tp, dotted, source_of(dotted), fields[key].metadata.get("evaluation_only"))
    return cls(**kwargs)


def config_from_dict(data: dict, source: str = "config", overridden: dict[str, str] | None = None) -> Config:
    """Validate a nested mapping into a ``Config`` (unknown keys, wrong types and out-of-range
    values raise). ``overridden`` maps dotted keys to the ``--set`` item that gave them, so an
    error about such a key (or a key inside such a section) names the override instead of ``source``."""
    overridden = overridden or {}

    def source_of(key: str) -> str:
        parts = key.split(".")
        for n in range(len(parts), 0, -1):
            if ".".join(parts[:n]) in overridden:
                return overridden[".".join(parts[:n])]
        return source

    cfg = _build(Config, data, "", source_of)
    _check_ranges(cfg, source_of)
    return cfg


def _check_ranges(cfg: Config, source_of) -> None:
    env, t = cfg.env, cfg.train
    at_least_1, unit, positive = "must be ≥ 1", "must be in [0, 1]", "must be > 0"
    checks = [
        ("env.num_envs", env.num_envs >= 1, at_least_1),
        ("env.history", env.history >= 1, at_least_1),
        ("sim.substeps", cfg.sim.substeps >= 1, at_least_1),
        ("sim.timestep", cfg.sim.timestep > 0, positive),
        ("env.throws.standing_fraction", 0 <= env.throws.standing_fraction <= 1, unit),
        ("env.throws.up_fraction", 0 <= env.throws.up_fraction <= 1, unit),
        ("env.throws.max_flight", env.throws.max_flight > 0, positive),
        ("env.camera.supersample", env.camera.supersample >= 1, at_least_1),
        ("env.camera.pool_percentile", 0 <= env.camera.pool_percentile <= 1, unit),
        ("env.camera.far", env.camera.far > env.camera.near > 0.0, "must be > env.camera.near > 0"),
        ("env.camera.frame_offsets",
         len(env.camera.frame_offsets) >= 1 and all(o >= 0 for o in env.camera.frame_offsets),
         "must be a non-empty list of offsets ≥ 0"),
        ("env.camera.clutter_fraction", 0 <= env.camera.clutter_fraction <= 1, unit),
        ("env.camera.clutter_blobs", env.camera.clutter_blobs >= 0, "must be ≥ 0"),
        ("env.camera.mount_position_noise", env.camera.mount_position_noise >= 0 and env.camera.mount_angle_noise >= 0
         and 0 <= env.camera.fovy_noise < 1, "must be ≥ 0, as must mount_angle_noise, and fovy_noise in [0, 1)"),
        ("env.camera.clutter_chance", 0 <= env.camera.clutter_chance <= 1, unit),
        ("env.camera.occluder_swap_fraction", 0 <= env.camera.occluder_swap_fraction <= 1, unit),
        ("env.camera.clutter_half_size", 0 < env.camera.clutter_half_size[0] <= env.camera.clutter_half_size[1],
         "must be a pair 0 < low ≤ high (fractions of the frame)"),
        ("env.camera.clutter_lateral_bound", env.camera.clutter_lateral_bound >= 0
         and env.camera.clutter_depth_bound >= 0 and env.camera.clutter_lateral_walk >= 0
         and env.camera.clutter_depth_walk >= 0, "must be ≥ 0, as must every clutter walk and bound"),
        ("env.estimator.supersample", env.estimator.supersample >= 1, at_least_1),
        ("env.estimator.far", env.estimator.far > env.estimator.near > 0.0, "must be > env.estimator.near > 0"),
        ("env.estimator.ball_radius", env.estimator.ball_radius > 0, positive),
        ("env.estimator.outlier_gate", env.estimator.outlier_gate > 0, positive),
        ("env.estimator.min_pixels", env.estimator.min_pixels >= 1, at_least_1),
        ("env.estimator.bearing_noise", env.estimator.bearing_noise > 0, positive),
        ("env.estimator.depth_offset", env.estimator.depth_offset >= 0 and env.estimator.depth_jitter >= 0
         and env.estimator.depth_offset + env.estimator.depth_jitter > 0,
         "must be ≥ 0, as must depth_jitter, and not both 0 (the measurement needs a variance)"),
        ("env.estimator.accel_noise", env.estimator.accel_noise > 0, positive),
        ("env.estimator.init_vel_std", env.estimator.init_vel_std > 0, positive),
        ("env.estimator.drag", env.estimator.drag >= 0, "must be ≥ 0 (0: off)"),
        ("env.estimator.restitution", 0 <= env.estimator.restitution <= 1, unit),
        ("env.estimator.bounce_friction", 0 <= env.estimator.bounce_friction <= 1, unit),
        ("env.estimator.gate", env.estimator.gate > 0, positive),
        ("env.estimator.min_frames", env.estimator.min_frames >= 1, at_least_1),
        ("env.estimator.max_missed", env.estimator.max_missed >= 0, "must be ≥ 0"),
        ("env.estimator.max_rejected", env.estimator.max_rejected >= 1, at_least_1),
        ("env.gimbal_aim", env.gimbal_aim == "oracle" or env.perception == "gimbal",
         "is for a gimbal policy (env.perception gimbal)"),
        ("env.ball_source", env.ball_source == "truth" or env.perception == "state"
         or env.barrier == "joint_cbf_filter",
         "feeds a state-oracle policy's ball terms and the +filter (env.barrier joint_cbf_filter, evaluation): "
         f"this {env.perception} cell with barrier {env.barrier} reads neither"),
        ("env.tracker.max_rate", env.tracker.max_rate > 0, positive),
        ("env.tracker.lead_time", env.tracker.lead_time >= 0, "must be ≥ 0 (0: aim at the estimate itself)"),
        ("env.tracker.hold_time", env.tracker.hold_time >= 0, "must be ≥ 0 (0: return to nominal at once)"),
        ("env.tracker.min_closing_speed", env.tracker.min_closing_speed >= 0, "must be ≥ 0"),
        ("env.tracker.min_height", env.tracker.min_height >= 0, "must be ≥ 0"),
        ("env.home.fraction", 0 <= env.home.fraction <= 1, unit),
        ("env.handover.fraction", 0 <= env.handover.fraction <= 1, unit),
        ("env.handover.fraction", env.handover.fraction == 0 or bool(env.handover.walk_policy),
         "needs env.handover.walk_policy: the walk policy's export (e.g. policies/walk), or a list of them"),
        ("env.handover.wander_fraction", 0 <= env.handover.wander_fraction <= 1, unit),
        ("env.walking.fraction", 0 <= env.walking.fraction <= 1, unit),
        ("env.walking.fraction", env.walking.fraction == 0 or env.task == "dodge", "is for the dodge task"),
        ("env.handover.fraction", env.handover.fraction == 0 or (env.task == "dodge" and t.learner != "sac"),
         "needs a dodge cell trained by PPO or DAgger (SAC's replay keeps the policy's own actions, not the "
         "walk policy's)"),
        ("env.reference_init", 0 <= env.reference_init <= 1, unit),
        ("train.max_iterations", t.max_iterations >= 1, at_least_1),
        ("train.ppo.num_steps_per_env", t.ppo.num_steps_per_env >= 1, at_least_1),
        ("train.sac.num_steps_per_env", t.sac.num_steps_per_env >= 1, at_least_1),
        ("train.distill.num_steps_per_env", t.distill.num_steps_per_env >= 1, at_least_1),
        ("train.actor_network", t.actor_network == "mlp" or env.perception in ("fixed_camera", "gimbal"),
         "is for a camera policy (env.perception fixed_camera or gimbal)"),
        ("train.conv_latent", t.conv_latent >= 1, at_least_1),
        ("train.distill.dataset_size", t.distill.dataset_size >= 0, "must be ≥ 0 (0: the last rollout only)"),
        ("train.distill.batch_size", t.distill.batch_size >= 1, at_least_1),
        ("train.distill.reuse", t.distill.reuse > 0, positive),
        ("train.distill.learning_rate", t.distill.learning_rate > 0, positive),
        ("train.distill.final_learning_rate", 0 < t.distill.final_learning_rate <= t.distill.learning_rate,
         "must be > 0 and ≤ train.distill.learning_rate"),
        ("train.distill.decay_iterations", t.distill.decay_iterations >= 0, "must be ≥ 0 (0: a constant step size)"),
        ("train.save_interval", t.save_interval >= 1, at_least_1),
        ("train.keep_checkpoints", t.keep_checkpoints >= 0, "must be ≥ 0 (0: keep every one)"),
        ("train.ppo.learning_rate", t.ppo.learning_rate > 0, positive),
        ("train.ppo.num_learning_epochs", t.ppo.num_learning_epochs >= 1, at_least_1),
        ("train.ppo.num_mini_batches", t.ppo.num_mini_batches >= 1, at_least_1),
        ("train.ppo.clip_param", t.ppo.clip_param > 0, positive),
        ("train.ppo.gamma", 0 < t.ppo.gamma <= 1, "must be in (0, 1]"),
        ("train.ppo.lam", 0 <= t.ppo.lam <= 1, unit),
        ("train.ppo.entropy_coef", t.ppo.entropy_coef >= 0, "must be ≥ 0"),
        ("train.ppo.desired_kl", t.ppo.desired_kl > 0, positive),
        ("train.ppo.max_grad_norm", t.ppo.max_grad_norm > 0, positive),
        ("train.ppo.init_noise_std", t.ppo.init_noise_std > 0, positive),
        ("train.sac.actor_learning_rate", t.sac.actor_learning_rate > 0, positive),
        ("train.sac.critic_learning_rate", t.sac.critic_learning_rate > 0, positive),
        ("train.sac.alpha_learning_rate", t.sac.alpha_learning_rate > 0, positive),
        ("train.sac.max_grad_norm", t.sac.max_grad_norm >= 0, "must be ≥ 0 (0: no clip)"),
        ("train.sac.weight_decay", t.sac.weight_decay >= 0, "must be ≥ 0"),
        ("train.sac.init_alpha", t.sac.init_alpha > 0, positive),
        ("train.sac.actor_update_interval", t.sac.actor_update_interval >= 1, at_least_1),
        ("train.sac.num_warmup_transitions", t.sac.num_warmup_transitions >= 0, "must be ≥ 0"),
        ("train.amp.learning_rate", t.amp.learning_rate > 0, positive),
        ("train.amp.grad_penalty", t.amp.grad_penalty >= 0, "must be ≥ 0"),
        ("train.amp.replay_size", t.amp.replay_size >= 1, at_least_1),
        ("train.amp.max_grad_norm", t.amp.max_grad_norm > 0, positive),
        ("train.distill.learning_rate", t.distill.learning_rate > 0, positive),
        ("train.distill.max_grad_norm", t.distill.max_grad_norm > 0, positive),
        ("train.max_minutes", t.max_minutes >= 0, "must be ≥ 0 (0: no limit)"),
        ("train.amp.task_share", 0 <= t.amp.task_share <= 1, unit),
        ("train.amp.pairs_per_step", t.amp.pairs_per_step > 0, positive),
        ("train.amp.num_batches", t.amp.num_batches >= 1, at_least_1),
        ("train.ppo.min_action_std", t.ppo.min_action_std > 0, positive),
        ("train.sac.updates_per_step", t.sac.updates_per_step >= 1, at_least_1),
        ("train.sac.batch_size", t.sac.batch_size >= 1, at_least_1),
        ("train.sac.num_return_steps", t.sac.num_return_steps >= 1, at_least_1),
        ("train.sac.replay_per_world", t.sac.replay_per_world >= t.sac.num_return_steps,
         "must be ≥ train.sac.num_return_steps"),
        ("train.sac.gamma", 0 < t.sac.gamma <= 1, "must be in (0, 1]"),
        ("train.sac.tau", 0 < t.sac.tau <= 1, "must be in (0, 1]"),
        ("train.sac.num_critics", t.sac.num_critics >= 2, "must be ≥ 2 (the target takes the lowest)"),
        ("train.sac.num_bins", t.sac.num_bins >= 2, "must be ≥ 2"),
        ("train.sac.value_range", t.sac.value_range[0] < t.sac.value_range[1], "must be [low, high] with low < high"),
        ("train.sac.action_bound", t.sac.action_bound > 0, positive),
    ]
    for key, ok, rule in checks:
        if not ok:
            section, _, name = key.rpartition(".")
            value = getattr(_section(cfg, section), name)
            raise ConfigError(f"{source_of(key)}: {key} = {_shown(value)} {rule}")
    if t.distill.teacher and t.algorithm != "ppo":
        raise ConfigError(f"{source_of('train.algorithm')}: train.algorithm = {t.algorithm} does not apply with "
                          f"train.distill.teacher = {t.distill.teacher} (a teacher makes the run DAgger): drop one "
                          "of the two")
    for name, section in (("env.throws", env.throws), ("env.camera", env.camera),
                          ("env.randomization", env.randomization), ("env.walk", env.walk)):
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            if isinstance(value, tuple) and len(value) == 2 and f.name != "frame_offsets" and value[0] > value[1]:
                key = f"{name}.{f.name}"
                raise ConfigError(f"{source_of(key)}: {key}: low {value[0]} > high {value[1]}")


def _section(cfg: Config, dotted: str):
    node = cfg
    for part in dotted.split(".") if dotted else ():
        node = getattr(node, part)
    return node


def _shown(value) -> str:
    return str(list(value)) if isinstance(value, tuple) else str(value)


def load_config(name: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Load a YAML config (path or bare name in ``configs/``) and apply ``key=value`` overrides,
    in order (a later override of the same key wins)."""
    data: dict = {}
    source = "overrides"
    if name is not None:
        path = resolve_config_path(name)
        data = _read_yaml(path)
        source = str(path)
    return config_with_overrides(data, overrides, source)


def config_with_overrides(data: dict, overrides: list[str] | tuple[str, ...] = (), source: str = "config") -> Config:
    """``load_config`` of a nested mapping (e.g. the config saved in a checkpoint) named ``source``."""
    data = copy.deepcopy(data)
    overridden = {}
    for item in overrides:
        keys, value = _parse_override(item)
        node = data
        for k in keys[:-1]:
            nxt = node[k] = _enabled_shorthand(node.get(k, {}))
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: '{k}' is not a section")
            node = nxt
        if isinstance(node.get(keys[-1]), dict) and isinstance(value, (dict, bool)):  # a section: add up
            value = _merge(node[keys[-1]], _enabled_shorthand(value))
        node[keys[-1]] = value
        overridden[".".join(keys)] = f"--set {item}"
    return config_from_dict(data, source, overridden)


def repeated_overrides(overrides: list[str] | tuple[str, ...]) -> list[str]:
    """One line for each key that ``overrides`` set more than once to different values, naming
    the item that wins: the last (``load_config`` applies them in order, so a command line can
    add to one that sets defaults, as ``scripts/gpu_job.sh`` does)."""
    given: dict[str, list[str]] = {}
    for item in overrides:
        if "=" in item:
            given.setdefault(item.partition("=")[0].strip(), []).append(item.strip())
    return [f"--set {key} given {len(items)} times: {items[-1]} wins (the last), not {', '.join(items[:-1])}"
            for key, items in given.items() if len(set(items)) > 1]


def overridden_keys(overrides: list[str] | tuple[str, ...]) -> set[str]:
    """The dotted keys that ``--set`` items name (e.g. to tell whether the user chose a value)."""
    return {".".join(_parse_override(item)[0]) for item in overrides}


def config_to_dict(cfg: Config) -> dict:
    """Plain nested dict (tuples as lists) for saving next to results and checkpoints."""

    def conv(v):
        if isinstance(v, tuple):
            return list(v)
        if isinstance(v, dict):
            return {k: conv(x) for k, x in v.items()}
        return v

    return conv(dataclasses.asdict(cfg))
