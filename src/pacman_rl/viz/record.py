"""Looking at benchmark throws: a rerun recording (robot meshes, ball, depth, barrier, outcome; with
``env.ball_source=estimator`` the estimated ball, its covariance ellipsoid and validity beside the
true one) and the per-throw barrier trace plot (minimum clearance over time, hits marked).

Owns only presentation: it reads env state through ``observe(env, step)`` callbacks and writes
files; it never changes the simulation.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import torch

from pacman_rl.envs import barriers as B
from pacman_rl.sim.scene import ROBOT_COLLISION_GROUP


def min_clearance(env) -> torch.Tensor:
    """(N,) linear clearance between the ball and the closest link sphere, m (negative: touching)."""
    pos, vel = B.link_points(env.link_table, env._frames)
    st = env._state()
    h, _ = B.link_clearance(st["ball_pos_w"], st["ball_vel_w"], env.sim.ball_radius, pos, vel, env.link_table.radius)
    return h.min(dim=-1).values + env.link_table.margin  # clearance to the collision geoms themselves


class ClearanceTrace:
    """``on_step`` callback for ``run_reset_regime``: records the minimum clearance while a ball flies."""

    def __init__(self):
        self.rows: list[np.ndarray] = []
        self.flying: list[np.ndarray] = []

    def __call__(self, env, step: int) -> None:
        self.rows.append(min_clearance(env).cpu().numpy())
        self.flying.append(env.launcher.in_flight.cpu().numpy().copy())  # .numpy() of a CPU tensor aliases it

    def plot(self, path: Path, hits: list[bool], dt: float, title: str = "") -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        h = np.stack(self.rows, 1)  # (N, T)
        fly = np.stack(self.flying, 1)
        fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
        for i in range(h.shape[0]):
            t = np.flatnonzero(fly[i])
            if t.size == 0:
                continue
            t = t[: np.argmax(np.diff(t) > 1) + 1] if np.any(np.diff(t) > 1) else t  # the first flight only
            ax.plot((t - t[0]) * dt, h[i, t], color="tab:red" if hits[i] else "tab:blue", lw=0.8, alpha=0.7)
            if hits[i]:
                k = t[np.argmin(h[i, t])]
                ax.plot((k - t[0]) * dt, h[i, k], "x", color="tab:red", ms=5)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xlabel("time since launch, s")
        ax.set_ylabel("min clearance ball–robot, m")
        ax.set_ylim(-0.1, 1.5)
        ax.set_title(title or "per-throw barrier trace (red: hit)", fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)


class RerunRecorder:
    """``on_step`` callback writing a rerun recording of selected worlds (throws)."""

    def __init__(self, path: str | Path, worlds: list[int], model: mujoco.MjModel):
        import rerun as rr

        self.rr = rr
        self.worlds = worlds
        self.model = model
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        rr.init("pacman_eval")
        rr.save(str(path))
        self._meshes_logged = False

    def _log_meshes(self, env) -> None:
        """Robot collision capsules as meshes (trimesh), one entity per body, in body frames."""
        import trimesh

        rr, m = self.rr, self.model
        for w in self.worlds:
            for g in range(m.ngeom):
                if m.geom_group[g] != ROBOT_COLLISION_GROUP:
                    continue
                r, half = float(m.geom_size[g, 0]), float(m.geom_size[g, 1])
                if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE:
                    mesh = trimesh.creation.capsule(height=2 * half, radius=r, count=[8, 8])
                else:
                    mesh = trimesh.creation.icosphere(subdivisions=1, radius=r)
                mat = np.eye(4)
                rot = np.zeros(9)
                mujoco.mju_quat2Mat(rot, m.geom_quat[g])
                mat[:3, :3], mat[:3, 3] = rot.reshape(3, 3), m.geom_pos[g]
                mesh.apply_transform(mat)
                body = m.body(int(m.geom_bodyid[g])).name
                rr.log(f"world{w}/robot/{body}/geom{g}", rr.Mesh3D(vertex_positions=mesh.vertices,
                                                                  triangle_indices=mesh.faces), static=True)
        self._meshes_logged = True

    def __call__(self, env, step: int) -> None:
        rr = self.rr
        if not self._meshes_logged:
            self._log_meshes(env)
        rr.set_time("step", sequence=step)
        xpos, xquat = env.sim.xpos.cpu().numpy(), env.sim.xquat.cpu().numpy()
        clearance = min_clearance(env).cpu().numpy()
        st = env._state()
        ball = st["ball_pos_w"].cpu().numpy()
        ball_vel = st["ball_vel_w"].cpu().numpy()
        radius = env.sim.ball_radius.cpu().numpy()
        est = env.ball_source.estimate  # None unless env.ball_source = estimator
        if est is not None:
            est_pos, est_vel = est.pos_w.cpu().numpy(), est.vel_w.cpu().numpy()
            est_cov, est_valid = est.cov_w.cpu().numpy(), est.valid.cpu().numpy()
        for w in self.worlds:
            for b in env.sim.index.robot_bodies:
                q = xquat[w, b]
                rr.log(f"world{w}/robot/{self.model.body(int(b)).name}",
                       rr.Transform3D(translation=xpos[w, b], quaternion=[q[1], q[2], q[3], q[0]]))
            rr.log(f"world{w}/ball", rr.Points3D([ball[w]], radii=[radius[w]], colors=[[255, 120, 30]]))
            rr.log(f"world{w}/min_clearance", rr.Scalars(float(clearance[w])))
            if est is not None:
                log_estimate(rr, f"world{w}", est_pos[w], est_vel[w], est_cov[w], bool(est_valid[w]),
                             env.cfg.env.estimator.ball_radius, ball[w], ball_vel[w])
            if env.perception.uses_camera:
                rr.log(f"world{w}/depth", rr.DepthImage(env.perception.frame_m[w].cpu().numpy(), meter=1.0))
            if bool(env.last_hit[w]):
                rr.log(f"world{w}/outcome", rr.TextLog("hit"))
            if bool(env.last_fall[w]):
                rr.log(f"world{w}/outcome", rr.TextLog("fall"))


def covariance_ellipsoid(cov: np.ndarray, sigmas: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(3, 3) position covariance → (half sizes (3,), rotation quaternion x y z w (4,)) of its
    ``sigmas``-σ ellipsoid (rerun's ``Ellipsoids3D``)."""
    eigval, eigvec = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.linalg.det(eigvec) < 0:
        eigvec[:, 0] = -eigvec[:, 0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(eigvec, dtype=np.float64).reshape(-1))
    return sigmas * np.sqrt(np.clip(eigval, 0.0, None)), np.array([quat[1], quat[2], quat[3], quat[0]])


def log_estimate(rr, path: str, pos: np.ndarray, vel: np.ndarray, cov: np.ndarray, valid: bool, radius: float,
                 true_pos: np.ndarray | None = None, true_vel: np.ndarray | None = None) -> None:
    """One frame of the ball-state estimate under ``path``: the estimated ball (blue; cleared when
    the track is not valid), its 2-σ position ellipsoid, its velocity, the validity flag, and,
    where given, the true ball's velocity and the position error."""
    rr.log(f"{path}/estimate_valid", rr.Scalars(float(valid)))
    if valid:
        half, quat = covariance_ellipsoid(cov[:3, :3])
        rr.log(f"{path}/estimate", rr.Points3D([pos], radii=[radius], colors=[[40, 120, 255]]))
        rr.log(f"{path}/estimate_cov", rr.Ellipsoids3D(centers=[pos], half_sizes=[half], quaternions=[quat],
                                                        colors=[[40, 120, 255, 90]]))
        rr.log(f"{path}/estimate_vel", rr.Arrows3D(origins=[pos], vectors=[0.1 * vel], colors=[[40, 120, 255]]))
        rr.log(f"{path}/estimate_pos_sd", rr.Scalars(float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0)))))
        if true_pos is not None:
            rr.log(f"{path}/estimate_error", rr.Scalars(float(np.linalg.norm(pos - true_pos))))
    else:
        for name in ("estimate", "estimate_cov", "estimate_vel"):
            rr.log(f"{path}/{name}", rr.Clear(recursive=False))
    if true_pos is not None and true_vel is not None:
        rr.log(f"{path}/ball_vel", rr.Arrows3D(origins=[true_pos], vectors=[0.1 * true_vel], colors=[[255, 120, 30]]))


def chain(*callbacks):
    """One ``on_step`` callback calling several."""
    live = [c for c in callbacks if c is not None]
    return (lambda env, step: [c(env, step) for c in live]) if live else None



class LoopRecorder:
    """``recorder`` of ``DeployLoop``: joint targets, depth frame, mode and gate decisions in rerun;
    with ``--ball-source estimator`` the estimated ball (its covariance, validity) beside the true
    one where the backend has it, relative to the pelvis in the heading frame."""

    def __init__(self, path: str | Path):
        import rerun as rr

        self.rr = rr
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        rr.init("pacman_play")
        rr.save(str(path))
        self.step = 0

    def __call__(self, loop, obs, q_target, frame) -> None:
        rr = self.rr
        rr.set_time("step", sequence=self.step)
        self.step += 1
        rr.log("targets", rr.Scalars(np.asarray(q_target, dtype=np.float64)))  # 29 series, policy joint order
        rr.log("mode", rr.TextLog(f"{loop.mode} (dodge weight {loop.blend:.2f})"))
        if frame is not None:
            rr.log("depth", rr.DepthImage(np.asarray(frame, dtype=np.float32), meter=1.0))
        if loop.last_report is not None:
            rep = loop.last_report
            rr.log("gate", rr.TextLog(f"{'accept' if rep.accepted else 'reject'}: {rep.reason}"))
        # the ball relative to the pelvis, heading frame: the truth where the backend has it, the estimate
        truth = loop.true_ball
        if truth is not None and truth.live:
            rr.log("ball_h/ball", rr.Points3D([truth.pos_h], radii=[0.1], colors=[[255, 120, 30]]))
        elif truth is not None:
            rr.log("ball_h/ball", rr.Clear(recursive=False))
        if loop.estimator is not None and loop.estimator.estimate_h is not None:
            pos, vel, cov = loop.estimator.estimate_h
            log_estimate(rr, "ball_h", pos, vel, cov, bool(loop.estimator.estimate.valid[0]),
                         loop.estimator.cfg.ball_radius, truth.pos_h if truth is not None else None,
                         truth.vel_h if truth is not None else None)
