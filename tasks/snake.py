"""The snake robot of the paper's section 6.3: nine segments, eight variable-stiffness joints
(Qbmove-like), driven by Cohen's CPG; the agent commands the stiffness of every joint and is paid
``-|y|`` (sideways deviation of the head, eq. 37) while the CPG drives it forward along ``x``.

Model (each choice is a documented interpretation; the paper gives none of these numbers):

* **Body.** 9 boxes of 0.10 x 0.07 x 0.07 m and 0.5 kg (one Qbmove with its flange each),
  chained by 8 revolute joints about the vertical axis, pybullet reduced coordinates, one
  ``BulletClient(DIRECT)`` per env. Segment 0 is the tail; segment 8 is the head carrying the AR
  marker, so joint ``i`` sits between segments ``i`` and ``i + 1`` and the CPG wave (which runs
  from joint 7 toward joint 0) pushes the body head first along ``+x``.
* **Casters.** pybullet's ``anisotropicFriction`` does not hold a box against sideways sliding
  (checked: a 1 N sideways push slides a 0.5 kg box with mu = 1 by 0.16 m in one second), so there
  is no ground contact at all: gravity is off, the model is planar, and each segment gets an
  explicit caster force at its centre every physics step, a smoothed Coulomb friction
  ``-mu m g tanh(v / v_eps)`` computed separately along the segment's axis (rolling, ``mu_axial``)
  and across it (skidding, ``mu_lateral``). The normal load ``m g`` is the segment's weight.
* **Actuators.** ``tau = clip(K(k) (theta_ref - theta_meas) - D theta_dot, +-tau_max)`` with
  ``K(k) = K_min + (K_max - K_min) k`` (0.5 to 10 N m/rad, about the Qbmove Advanced range),
  ``D`` = 0.02 N m s/rad and ``tau_max`` = 3 N m, re-sent every physics step (default motors
  disabled). The stiffness follows the command with a first-order lag (``k_lag`` = 0.1 s); the
  observed stiffness is that lagged value plus Gaussian noise (``k_noise``), "different from the
  command value due to control accuracy".
* **Asymmetry.** A perfectly symmetric model walks straight whatever the stiffness. Every joint
  encoder carries a fixed calibration error ``zero_offset`` (0.01 rad, the same robot in every
  episode): the controller and the observation use ``theta_meas = theta + zero_offset``, so the
  body holds a small constant curvature (0.08 rad summed over the joints) and every constant
  stiffness drifts sideways, the stiffest most, while a stiffness modulated with the CPG phase
  can cancel it (``docs/tasks/snake.md``). Without the offset the drift is 0.00-0.02 m for
  every constant.
* **CPG** (eqs. 33-34). The printed eq. 33 has no sine and is unstable taken literally; we use
  Cohen's standard chain ``dzeta_i = u_r + sum_{j = i +- 1} alpha sin(zeta_j - zeta_i -+ u_eta)``
  with ``theta_ref_i = u_A sin(zeta_i)`` (alpha = 2, u_r = 10, u_eta = 1, u_A = pi/4,
  dt = 0.02 s, Euler as printed). It starts phase-locked (``zeta_i = phi + i u_eta``) with a
  random ``phi`` per episode, so no start transient dominates; ``info["cpg_phase"]`` reports
  ``zeta mod 2 pi``. Our addition: the amplitude ramps in linearly over the first
  ``amplitude_ramp`` = 1 s (``u_A`` scaled by ``t / 1 s``). Without it the straight start body is
  jerked into a 45-degree wave and the heading it keeps depends on the random phase (final ``y``
  spread 0.2-0.9 m across seeds at k = 0-1 without an offset; 0.02-0.1 m with the ramp).
  ``amplitude_ramp=0`` gives the literal start.
* **Observation** (34, eq. 35): ``theta_0..7`` (measured), ``theta_dot_0..7``, ``tau_0..7``
  (applied at the last physics step), ``k_0..7`` (measured), then the head ``x, y`` (m).
* **Action** (8): the unbounded version of the stiffness, ``k = sigmoid(a)``; the Box is
  [-10, 10] so that agents and ``check_env`` get finite bounds (sigmoid(10) = 1 - 5e-5).
* **Episode.** Control step 0.02 s = 4 physics steps of 5 ms; at most 2000 steps. Reset:
  straight body (theta = 0), k = 0.5, head at the origin facing ``+x``. The episode terminates
  when the head leaves the camera's field: the goal ``x >= 3 m`` (nothing more is charged), or
  ``|y| > 1 m`` or ``x < -0.5 m`` (the remaining steps up to the limit are charged at the worst
  in-field rate, -1 each, so leaving sideways or backwards never pays better than staying).
  The reward ``-|y|`` uses the true head position, never the (possibly corrupted) observation.
  The simulated snake is fast (about 0.6 m/s): an episode reaches the goal in 250-370 steps,
  so the paper's 2000-step limit is a bound that is not reached.
* **Variation between episodes** (options, all off by default; the registered task uses
  none of them). With the defaults the only thing that differs between episodes is the CPG
  phase (and the stiffness noise), so the drift is nearly the same every episode and an
  open-loop stiffness profile can cancel it. For studying when the marker is needed:
  ``zero_offset_spread`` adds a per-episode offset, uniform in ``+-spread`` rad and common to
  every joint, to ``zero_offset`` (the robot recalibrated, or its cables pulling differently,
  each run); ``heading_spread`` turns the straight start body by a per-episode yaw, uniform
  in ``+-spread`` rad, about the head (the robot set down by hand); ``mu_lateral_asymmetry``
  ``a`` makes skidding toward a segment's left cost ``(1 + a) mu_lateral`` and toward its
  right ``(1 - a) mu_lateral`` (a floor or casters that favour one side). The per-episode
  draws come after the CPG phase and only when a spread is > 0, so the default episodes are
  unchanged; ``info`` reports ``zero_offset`` and ``initial_yaw``.

What the code does: ``SnakeEnv`` builds the body in pybullet at every reset, runs the CPG and
the actuator law at every control step, applies the casters at every physics step, and
returns the observation, ``-|y|`` and the field's termination rules; ``make_snake`` adds the
time limit; the module registers the task ``snake`` with its success rule and the marker
failure presets. The measurements behind the model and the success rule (constant and
searched stiffness, open loop against y-feedback, the options above) and the commands that
produce them are in ``docs/tasks/snake.md``; the yardstick controllers are in
``protocols.snake_search``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from tasks.registry import SuccessRule, TaskSpec, register

__all__ = ["N_JOINTS", "SNAKE_LABELS", "SNAKE_PRESETS", "SnakeEnv", "make_snake"]


def _pybullet():
    """pybullet and its client class, imported when a snake is first built, so that the task
    registry (every other task) loads on a machine without pybullet."""
    import pybullet
    from pybullet_utils import bullet_client

    return pybullet, bullet_client


N_JOINTS = 8
N_SEGMENTS = N_JOINTS + 1

SNAKE_LABELS: tuple[str, ...] = (
    *(f"theta_{i}" for i in range(N_JOINTS)),
    *(f"theta_dot_{i}" for i in range(N_JOINTS)),
    *(f"tau_{i}" for i in range(N_JOINTS)),
    *(f"k_{i}" for i in range(N_JOINTS)),
    "x",
    "y",
)

_GRAVITY = 9.81


class SnakeEnv(gym.Env):
    """Snake robot with variable-stiffness joints on casters (see the module docstring).

    >>> env = SnakeEnv()
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, info["cpg_phase"].shape
    ((34,), (8,))
    >>> env.close()
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        *,
        max_episode_steps: int = 2000,
        # body
        segment_length: float = 0.10,  # m
        segment_width: float = 0.07,  # m
        segment_mass: float = 0.5,  # kg
        mu_axial: float = 0.03,  # caster rolling friction along the segment
        mu_lateral: float = 0.6,  # caster skid friction across the segment
        v_eps: float = 0.05,  # m/s, smoothing of the Coulomb friction
        # actuators
        stiffness_min: float = 0.5,  # K(0), N m/rad
        stiffness_max: float = 10.0,  # K(1), N m/rad
        damping: float = 0.02,  # D, N m s/rad
        tau_max: float = 3.0,  # N m
        k_lag: float = 0.1,  # s, first-order lag of the stiffness
        k_noise: float = 0.01,  # std of the observed stiffness around the actual one
        zero_offset: float | tuple[float, ...] = 0.01,  # rad, encoder calibration error
        zero_offset_spread: float = 0.0,  # rad, per-episode common offset, uniform +-spread
        mu_lateral_asymmetry: float = 0.0,  # skid friction x (1 +- a) toward the left / right
        heading_spread: float = 0.0,  # rad, per-episode initial yaw, uniform +-spread
        # CPG, eqs. 33-34
        alpha: float = 2.0,  # alpha
        u_r: float = 10.0,  # u^r, rad/s
        u_eta: float = 1.0,  # u^eta, rad
        u_a: float = math.pi / 4,  # u^A, rad
        dt: float = 0.02,  # s, control step = CPG step
        amplitude_ramp: float = 1.0,  # s, u^A ramps in linearly from 0 (soft start)
        physics_substeps: int = 4,  # physics steps per control step (5 ms each)
        # field
        goal_x: float = 3.0,  # m
        field_half_width: float = 1.0,  # m
        back_margin: float = 0.5,  # m behind the start
        render_mode: str | None = None,
    ):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps!r}")
        if physics_substeps < 1:
            raise ValueError(f"physics_substeps must be >= 1, got {physics_substeps!r}")
        if zero_offset_spread < 0.0 or heading_spread < 0.0:
            raise ValueError(
                f"spreads must be >= 0, got zero_offset_spread={zero_offset_spread!r}, "
                f"heading_spread={heading_spread!r}"
            )
        if not -1.0 <= mu_lateral_asymmetry <= 1.0:
            raise ValueError(f"need |mu_lateral_asymmetry| <= 1, got {mu_lateral_asymmetry!r}")
        if not 0.0 <= stiffness_min <= stiffness_max:
            raise ValueError(
                f"need 0 <= stiffness_min <= stiffness_max, got {stiffness_min!r}, "
                f"{stiffness_max!r}"
            )
        self.max_episode_steps = int(max_episode_steps)
        self.segment_length = segment_length
        self.segment_width = segment_width
        self.segment_mass = segment_mass
        self.mu_axial = mu_axial
        self.mu_lateral = mu_lateral
        self.v_eps = v_eps
        self.stiffness_min = stiffness_min
        self.stiffness_max = stiffness_max
        self.damping = damping
        self.tau_max = tau_max
        self.k_lag = k_lag
        self.k_noise = k_noise
        self.zero_offset = np.broadcast_to(np.asarray(zero_offset, dtype=float), (N_JOINTS,)).copy()
        self.zero_offset_spread = float(zero_offset_spread)
        self.mu_lateral_asymmetry = float(mu_lateral_asymmetry)
        self.heading_spread = float(heading_spread)
        self.alpha = alpha
        self.u_r = u_r
        self.u_eta = u_eta
        self.u_a = u_a
        self.dt = dt
        self.amplitude_ramp = amplitude_ramp
        self.physics_substeps = int(physics_substeps)
        self.goal_x = goal_x
        self.field_half_width = field_half_width
        self.back_margin = back_margin

        self.action_space = spaces.Box(-10.0, 10.0, (N_JOINTS,), np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (len(SNAKE_LABELS),), np.float32)

        self._client: Any = None  # a pybullet_utils BulletClient, from the first reset
        self._pb: Any = None  # the pybullet module, from the first reset
        self._body = -1
        self._joints = list(range(N_JOINTS))
        self._links = list(range(N_JOINTS))  # pybullet links 0..7 = segments 1..8
        self._steps = 0
        self._zeta = np.zeros(N_JOINTS)
        self._k = np.full(N_JOINTS, 0.5)
        self._tau = np.zeros(N_JOINTS)
        self._head = (0.0, 0.0)
        # this episode's encoder offset and initial yaw (the spreads draw them at reset)
        self._offset = self.zero_offset.copy()
        self._yaw0 = 0.0

    # ---- world ----------------------------------------------------------------------------

    def _build(self) -> None:
        if self._client is None:
            self._pb, bullet_client = _pybullet()
            self._client = bullet_client.BulletClient(self._pb.DIRECT)
        pybullet, c = self._pb, self._client
        c.resetSimulation()
        c.setGravity(0, 0, 0)  # planar model: the casters carry the weight (module docstring)
        c.setPhysicsEngineParameter(
            fixedTimeStep=self.dt / self.physics_substeps,
            numSubSteps=1,
            numSolverIterations=10,
            deterministicOverlappingPairs=1,
        )
        half = [self.segment_length / 2, self.segment_width / 2, self.segment_width / 2]
        shape = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=half)
        ell = self.segment_length
        # base = segment 0 (tail) centred at x = -8 L; each joint frame sits at the front end
        # of the segment behind it, each following segment's centre half a length ahead.
        # With an initial yaw the straight body is turned about the head (kept at the origin).
        base_position = [-N_JOINTS * ell, 0.0, 0.0]
        base_orientation = [0.0, 0.0, 0.0, 1.0]
        if self._yaw0 != 0.0:
            yaw = self._yaw0
            base_position = [-N_JOINTS * ell * math.cos(yaw), -N_JOINTS * ell * math.sin(yaw), 0.0]
            base_orientation = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        self._body = c.createMultiBody(
            baseMass=self.segment_mass,
            baseCollisionShapeIndex=shape,
            basePosition=base_position,
            baseOrientation=base_orientation,
            linkMasses=[self.segment_mass] * N_JOINTS,
            linkCollisionShapeIndices=[shape] * N_JOINTS,
            linkVisualShapeIndices=[-1] * N_JOINTS,
            linkPositions=[[ell / 2, 0, 0]] + [[ell, 0, 0]] * (N_JOINTS - 1),
            linkOrientations=[[0, 0, 0, 1]] * N_JOINTS,
            linkInertialFramePositions=[[ell / 2, 0, 0]] * N_JOINTS,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * N_JOINTS,
            linkParentIndices=list(range(N_JOINTS)),
            linkJointTypes=[pybullet.JOINT_REVOLUTE] * N_JOINTS,
            linkJointAxis=[[0, 0, 1]] * N_JOINTS,
        )
        for link in [-1, *self._links]:
            c.changeDynamics(self._body, link, linearDamping=0.0, angularDamping=0.0)
        # disable the default velocity motors; torques are sent every physics step
        c.setJointMotorControlArray(
            self._body, self._joints, pybullet.VELOCITY_CONTROL, forces=[0.0] * N_JOINTS
        )

    def _read_joints(self) -> tuple[np.ndarray, np.ndarray]:
        states = self._client.getJointStates(self._body, self._joints)
        theta = np.fromiter((s[0] for s in states), float, N_JOINTS)
        theta_dot = np.fromiter((s[1] for s in states), float, N_JOINTS)
        return theta, theta_dot

    def _apply_casters(self) -> None:
        """Smoothed Coulomb caster force at each segment's centre, in the segment's frame."""
        c = self._client
        body = self._body
        pos, orn = c.getBasePositionAndOrientation(body)
        vel, _ = c.getBaseVelocity(body)
        segments = [(pos, orn, vel)]
        for s in c.getLinkStates(body, self._links, computeLinkVelocity=1):
            segments.append((s[0], s[1], s[6]))
        f_axial = self.mu_axial * self.segment_mass * _GRAVITY
        f_lateral = self.mu_lateral * self.segment_mass * _GRAVITY
        asym = self.mu_lateral_asymmetry
        inv_eps = 1.0 / self.v_eps
        # the base is index -1, links 0..7
        for index, (p, q, v) in enumerate(segments, start=-1):
            # planar yaw from the quaternion (x, y, z, w): heading (cos psi, sin psi)
            qx, qy, qz, qw = q
            ex = 1.0 - 2.0 * (qy * qy + qz * qz)
            ey = 2.0 * (qx * qy + qw * qz)
            norm = math.hypot(ex, ey)
            ex, ey = ex / norm, ey / norm
            v_axial = v[0] * ex + v[1] * ey
            v_lateral = -v[0] * ey + v[1] * ex
            fa = -f_axial * math.tanh(v_axial * inv_eps)
            fl = -f_lateral * math.tanh(v_lateral * inv_eps)
            if asym != 0.0:  # skidding toward the segment's left (+) costs (1 + asym)
                fl *= 1.0 + asym if v_lateral > 0.0 else 1.0 - asym
            force = [fa * ex - fl * ey, fa * ey + fl * ex, 0.0]
            c.applyExternalForce(body, index, force, p, self._pb.WORLD_FRAME)

    def _head_xy(self) -> tuple[float, float]:
        p = self._client.getLinkState(self._body, self._links[-1])[0]
        return float(p[0]), float(p[1])

    # ---- gymnasium API --------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        # phase-locked CPG (zeta_{i+1} - zeta_i = u_eta) with a random phase per episode
        phi = self.np_random.uniform(0.0, 2.0 * math.pi)
        # the per-episode draws come after phi (and only when enabled), so the default
        # episodes are unchanged
        self._offset = self.zero_offset.copy()
        if self.zero_offset_spread > 0.0:
            spread = self.zero_offset_spread
            self._offset = self._offset + self.np_random.uniform(-spread, spread)
        self._yaw0 = 0.0
        if self.heading_spread > 0.0:
            self._yaw0 = float(self.np_random.uniform(-self.heading_spread, self.heading_spread))
        self._build()
        self._steps = 0
        self._zeta = phi + self.u_eta * np.arange(N_JOINTS)
        self._k = np.full(N_JOINTS, 0.5)
        self._tau = np.zeros(N_JOINTS)
        self._head = self._head_xy()
        theta, theta_dot = self._read_joints()
        return self._observation(theta, theta_dot), self._info()

    def _cpg_step(self) -> None:
        """Cohen's chain of phase oscillators, eq. 33 with the sine (module docstring)."""
        z = self._zeta
        dz = np.full(N_JOINTS, self.u_r)
        dz[:-1] += self.alpha * np.sin(z[1:] - z[:-1] - self.u_eta)  # j = i + 1
        dz[1:] += self.alpha * np.sin(z[:-1] - z[1:] + self.u_eta)  # j = i - 1
        self._zeta = z + dz * self.dt

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.clip(np.asarray(action, dtype=float), -10.0, 10.0)
        k_command = 1.0 / (1.0 + np.exp(-a))
        # first-order lag of the actual stiffness toward the command
        self._k = self._k + (1.0 - math.exp(-self.dt / self.k_lag)) * (k_command - self._k)
        gain = self.stiffness_min + (self.stiffness_max - self.stiffness_min) * self._k
        self._cpg_step()
        ramp = 1.0
        if self.amplitude_ramp > 0.0:
            ramp = min(1.0, (self._steps + 1) * self.dt / self.amplitude_ramp)
        theta_ref = ramp * self.u_a * np.sin(self._zeta)  # eq. 34
        c = self._client
        for _ in range(self.physics_substeps):
            theta, theta_dot = self._read_joints()
            tau = gain * (theta_ref - (theta + self._offset)) - self.damping * theta_dot
            tau = np.clip(tau, -self.tau_max, self.tau_max)
            c.setJointMotorControlArray(
                self._body, self._joints, self._pb.TORQUE_CONTROL, forces=tau.tolist()
            )
            self._apply_casters()
            c.stepSimulation()
        self._tau = tau
        self._steps += 1
        x, y = self._head = self._head_xy()
        theta, theta_dot = self._read_joints()

        reward = -abs(y)  # eq. 37, from the true head position
        reached_goal = x >= self.goal_x
        left_field = abs(y) > self.field_half_width or x < -self.back_margin
        terminated = bool(reached_goal or left_field)
        if left_field and not reached_goal:
            # charge the remaining steps at the worst in-field rate
            reward -= float(max(self.max_episode_steps - self._steps, 0))
        info = self._info()
        info["reached_goal"] = bool(reached_goal)
        info["left_field"] = bool(left_field and not reached_goal)
        return self._observation(theta, theta_dot), float(reward), terminated, False, info

    def _observation(self, theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
        k_measured = self._k + self.k_noise * self.np_random.standard_normal(N_JOINTS)
        return np.concatenate(
            [
                theta + self._offset,  # the encoder reading
                theta_dot,
                self._tau,
                np.clip(k_measured, 0.0, 1.0),
                self._head,
            ]
        ).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        return {
            "cpg_phase": np.mod(self._zeta, 2.0 * math.pi),
            "head_xy": np.array(self._head),
            "stiffness": self._k.copy(),
            "zero_offset": self._offset.copy(),
            "initial_yaw": self._yaw0,
        }

    #: the top view's scale (pixels per metre) and the field it shows (x from, x to, half width)
    RENDER_SCALE, RENDER_FIELD = 100, (-1.0, 3.5, 1.2)

    def render(self) -> np.ndarray | None:
        """A top view of the field (``render_mode="rgb_array"``): the segments, head in red, the
        goal line, the field's side bounds. Drawn from the bodies' positions (the planar model
        has no visual meshes), so it needs no OpenGL."""
        if self.render_mode != "rgb_array" or self._client is None:
            return None
        from PIL import Image, ImageDraw

        x0, x1, half = self.RENDER_FIELD
        k = self.RENDER_SCALE
        size = (int((x1 - x0) * k), int(2 * half * k))

        def px(x: float, y: float) -> tuple[float, float]:
            return (x - x0) * k, (half - y) * k

        img = Image.new("RGB", size, (245, 245, 240))
        draw = ImageDraw.Draw(img)
        w = self.field_half_width
        draw.rectangle([px(-self.back_margin, w), px(x1, -w)], outline=(150, 150, 150), width=2)
        draw.line([px(self.goal_x, w), px(self.goal_x, -w)], fill=(40, 160, 40), width=3)
        c = self._client
        points = [c.getBasePositionAndOrientation(self._body)[0][:2]]
        points += [s[0][:2] for s in c.getLinkStates(self._body, self._links)]
        draw.line([px(*p) for p in points], fill=(60, 60, 60), width=max(2, int(0.05 * k)))
        for p in points[:-1]:
            r = 0.02 * k
            q = px(*p)
            draw.ellipse([q[0] - r, q[1] - r, q[0] + r, q[1] + r], fill=(90, 90, 90))
        hx, hy = px(*self._head)
        r = 0.03 * k
        draw.ellipse([hx - r, hy - r, hx + r, hy + r], fill=(210, 40, 40))
        return np.asarray(img)

    def close(self) -> None:
        if self._client is not None:
            try:
                self._client.disconnect()
            except self._pb.error:
                pass
            self._client = None


def make_snake(max_episode_steps: int = 2000, **kwargs: Any) -> gym.Env:
    """A :class:`SnakeEnv` limited to ``max_episode_steps`` (also used to charge leaving)."""
    env = SnakeEnv(max_episode_steps=max_episode_steps, **kwargs)
    return gym.wrappers.TimeLimit(env, max_episode_steps=max_episode_steps)


#: snake-specific failure presets (generic delay/loss presets live in protocols.failures)
SNAKE_PRESETS: dict[str, Any] = {
    # the paper's: while the true head is in the left part of the camera frame, the marker is
    # misdetected and x, y read a wrong constant. Measured: the head crosses [0.5, 1.0] m in
    # every episode (34-52 of its 250-370 steps, entering at step 77-127 for k = 1..0; 22 of 22
    # episodes under uniform random actions)
    "marker-occlusion": {
        "mode": "occlusion",
        "dims": ["x", "y"],
        "fill": "constant",
        "value": [0.0, 0.5],
        "region": ("x", 0.5, 1.0),
    },
    # the marker is lost 30% of the time in bursts of mean length 10, holding the last reading
    "marker-loss": {"mode": "occlusion", "dims": ["x", "y"], "fill": "hold", "p": 0.3, "burst": 10},
}

_SNAKE_SPEC = register(
    TaskSpec(
        name="snake",
        description="snake robot with 8 variable-stiffness joints driven by a CPG (sec. 6.3)",
        factory=make_snake,
        obs_labels=SNAKE_LABELS,
        action_size=N_JOINTS,
        max_episode_steps=2000,
        success=SuccessRule(
            threshold=-20.0,
            window=10,
            source="constant stiffness -45, random -50, searched open-loop profile -16..-22",
        ),
        tags=frozenset({"paper", "snake", "bullet"}),
        failure_presets=SNAKE_PRESETS,
    )
)


def make_snake_drift(max_episode_steps: int = 2000, **kwargs: Any) -> gym.Env:
    """:func:`make_snake` with ``heading_spread=0.1`` and ``goal_x=6.0`` unless overridden: the
    variant in which steering on the marker pays (``docs/tasks/snake.md``)."""
    kwargs.setdefault("heading_spread", 0.1)
    kwargs.setdefault("goal_x", 6.0)
    return make_snake(max_episode_steps=max_episode_steps, **kwargs)


# The registered snake's drift is the same every episode, so an open-loop policy cancels it and
# feedback on the marker gains nothing (docs/tasks/snake.md: best y-feedback -8.2 against best
# open loop -8.2). This variant sets the robot down at a random heading (+-0.1 rad, uniform) and
# puts the goal at 6 m (about 490 steps): there the y-feedback yardstick scores -18.8 +- 4.7 and
# the best open loop -55.4 +- 37.4 (``python -m protocols.snake_search --compare
# goal-6m-heading-spread-0.1 --seed 0``), and the feedback controller loses 39 points to the
# marker occlusion. The threshold -30 lies between the two: a run above it steers on the marker.
register(
    dataclasses.replace(
        _SNAKE_SPEC,  # the same observation, action, episode limit and failure presets
        name="snake-drift",
        description="the snake with a random start heading (+-0.1 rad) and the goal at 6 m, "
        "where steering on the marker pays",
        factory=make_snake_drift,
        success=SuccessRule(
            threshold=-30.0,
            window=10,
            source="best open loop -55.4, y-feedback yardstick -18.8 (docs/tasks/snake.md)",
        ),
        tags=frozenset({"snake", "bullet"}),
        gym_id="",  # empty: register gives it its own, fffb/SnakeDrift-v0
    )
)
