"""The 3D robot scene (app/scene.py): poses against the kinematics, and one browser screenshot.

The unit tests drive a real ``viser.ViserServer`` on 127.0.0.1 without a browser and read the
handles' poses back; the browser test renders the scene in headless Chromium and saves
``test-artifacts/scene*.png``.
"""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import viser
from viser import transforms as vtf

from app.console import scene as sc
from app.console.scene import RobotScene, add_environment, follow_camera
from app.vendor import viser_private
from rada_model.dynamics import equilibrium_state
from rada_model.kinematics import mast_top, rot_ep, rot_er
from rada_model.kinematics import point_z_up as model_to_viewer
from rada_model.kinematics import rotation_z_up as rot_to_viewer
from rada_model.names import N_STATE, State
from tests import browser as br

TOL = 1e-9


@pytest.fixture(scope="module")
def server():
    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


_counter = iter(range(10**6))


def _robot(server, params, **kw) -> RobotScene:
    """A fresh robot under a unique prefix (the module shares one server)."""
    kw.setdefault("prefix", f"/r{next(_counter)}")
    return RobotScene(server.scene, params, **kw)


def _mat(wxyz) -> np.ndarray:
    return vtf.SO3(np.asarray(wxyz, dtype=float)).as_matrix()


def _tilted(params, phi=0.1, theta=-0.2, psi=0.7, x=0.4, y=-0.3) -> np.ndarray:
    s = equilibrium_state(params, psi=psi)
    s[[State.PHI, State.THETA, State.X, State.Y]] = phi, theta, x, y
    return s


# ------------------------------------------------------------------------------- conversions
def test_viewer_conversion_is_a_proper_rotation():
    rng = np.random.default_rng(0)
    R = rot_ep(*rng.uniform(-1, 1, 3))
    Rv = rot_to_viewer(R)
    assert np.allclose(Rv @ Rv.T, np.eye(3), atol=TOL)
    assert math.isclose(np.linalg.det(Rv), 1.0, abs_tol=TOL)
    assert np.allclose(rot_to_viewer(Rv), R, atol=TOL)  # an involution
    p = rng.normal(size=3)
    assert np.allclose(model_to_viewer(p), [p[0], -p[1], -p[2]])
    # a rotated point is the rotated drawn point
    assert np.allclose(model_to_viewer(R @ p), Rv @ model_to_viewer(p), atol=TOL)
    # model "up" (-z) is viewer +z
    assert np.allclose(model_to_viewer((0, 0, -1)), (0, 0, 1))


# ------------------------------------------------------------------------------- poses
def test_mast_top_matches_kinematics(server, params):
    r = _robot(server, params)
    s = _tilted(params)
    r.update(s, t=0.0)
    want = model_to_viewer(mast_top(s[State.PHI], s[State.THETA], s[State.PSI], s[State.X],
                                    s[State.Y], params.l))
    assert np.all(np.isfinite(r.top.position))
    assert np.max(np.abs(r.top.position - want)) < TOL
    Rv = rot_to_viewer(rot_ep(s[State.PHI], s[State.THETA], s[State.PSI]))
    assert np.allclose(_mat(r.mast.wxyz), Rv, atol=1e-9)
    assert np.allclose(_mat(r.top.wxyz), Rv, atol=1e-9)
    # the rod is drawn from the pivot to the top: its centre halfway, along the mast's axis
    rod_world = r.mast.position + _mat(r.mast.wxyz) @ r.rod.position
    assert np.allclose(rod_world, 0.5 * (r.mast.position + want), atol=1e-7)


def test_tilt_signs_follow_conventions(server, params):
    """Positive pitch moves the top toward -x, positive roll toward +y (model), z-up drawing."""
    r = _robot(server, params)
    s = equilibrium_state(params)
    s[State.THETA] = 0.2
    r.update(s, t=0.0)
    assert r.top.position[0] < -0.3 and abs(r.top.position[1]) < TOL and r.top.position[2] > 1.7
    s[State.THETA], s[State.PHI] = 0.0, 0.2
    r.update(s, t=0.1)
    assert r.top.position[1] < -0.3  # model +y is viewer -y
    assert abs(r.top.position[0]) < TOL


def test_wheels_sit_at_R_r_and_turn_with_yaw(server, params):
    r = _robot(server, params)
    psi = 0.7
    s = _tilted(params, psi=psi)
    r.update(s, t=0.0)
    Rc = _mat(r.cart.wxyz)
    assert np.allclose(Rc, rot_to_viewer(rot_er(psi)), atol=1e-9)
    centre = model_to_viewer((s[State.X], s[State.Y], 0.0))
    robot_xy = ((0.0, -1.0), (-1.0, 0.0), (0.0, 1.0), (1.0, 0.0))  # wheels 1..4 / R_r
    for i, wheel in enumerate(r.wheels):
        world = r.cart.position + Rc @ wheel.position
        d = world - centre
        assert math.isclose(math.hypot(d[0], d[1]), params.R_r, abs_tol=1e-9)
        # heading of the wheel in the earth frame = its robot-frame angle + psi
        e = rot_er(psi) @ np.array([*robot_xy[i], 0.0]) * params.R_r
        assert np.allclose(d[:2], model_to_viewer(e)[:2], atol=1e-9)
        # the wheel's lowest point touches the floor
        assert math.isclose(world[2] - params.r_w, sc.floor_z(params), abs_tol=1e-9)
        # axle: wheel 1 (drives along x) has its axle along y; every axle points at the centre
        axle_world = Rc @ _mat(wheel.wxyz)[:, 2]
        h = np.array([d[0], d[1], 0.0])
        assert np.allclose(axle_world, -h / np.linalg.norm(h), atol=1e-9)
    # in the robot frame wheel 1 (at model (0, -R_r), driving along x) has its axle along y
    assert np.allclose(np.abs(model_to_viewer(_mat(r.wheels[0].wxyz)[:, 2])), (0, 1, 0),
                       atol=1e-9)


def test_wheel_angle_spins_about_the_axle(server, params):
    r = _robot(server, params)
    s = equilibrium_state(params)
    r.update(s, t=0.0)
    R0 = [_mat(w.wxyz) for w in r.wheels]
    s[State.ALPHA1:State.ALPHA4 + 1] = (0.3, -0.5, 1.0, 2.0)
    r.update(s, t=0.1)
    for i, w in enumerate(r.wheels):
        a = s[State.ALPHA1 + i]
        rel = R0[i].T @ _mat(w.wxyz)
        assert np.allclose(rel, sc.rotation_about_z(a), atol=1e-9)
    # rolling: a positive angle moves the wheel's bottom point backwards against the drive
    # direction (contact point at rest), i.e. about up x d
    for i in range(4):
        d = model_to_viewer(sc.WHEEL_DRIVE_ROBOT[i])
        assert np.allclose(sc.wheel_axle_viewer(i), np.cross([0, 0, 1], d))


def test_propellers_advance_with_omega(server, params):
    r = _robot(server, params)
    s = equilibrium_state(params)
    omega = np.array([100.0, 300.0, 500.0, 0.0])
    s[State.OMEGA1:State.OMEGA4 + 1] = omega
    r.update(s, t=1.0)
    a0 = r.prop_angle.copy()
    r.update(s, t=1.02)
    step = sc.SPIN_DISPLAY_FACTOR * omega * 0.02 * np.array(sc.PROP_SPIN_SIGN)
    got = (r.prop_angle - a0 + math.pi) % (2 * math.pi) - math.pi
    assert np.allclose(got, step, atol=1e-9)
    assert got[3] == 0.0
    for i in range(4):
        assert np.allclose(_mat(r.blades[i].wxyz), sc.rotation_about_z(r.prop_angle[i]), atol=1e-9)
    # a slow redraw never steps more than MAX_SPIN_STEP (no aliasing)
    a1 = r.prop_angle.copy()
    r.update(s, t=11.0)
    jump = np.abs((r.prop_angle - a1 + math.pi) % (2 * math.pi) - math.pi)
    assert np.all(jump <= sc.MAX_SPIN_STEP + 1e-12) and jump[2] > 0.0
    # colours: nominal speed is green, zero grey, maximum red
    assert r.disks[3].color == tuple(int(v) for v in sc.PROP_COLOR_STOPPED)
    assert sc.propeller_color(r.omega_nom, r.omega_nom, r.omega_max) == tuple(
        int(v) for v in sc.PROP_COLOR_NOMINAL)
    assert sc.propeller_color(2 * r.omega_max, r.omega_nom, r.omega_max) == tuple(
        int(v) for v in sc.PROP_COLOR_MAX)


def test_propeller_positions_and_disk_normals(server, params):
    r = _robot(server, params)
    s = _tilted(params)
    r.update(s, t=0.0)
    L = rot_ep(s[State.PHI], s[State.THETA], s[State.PSI])
    X = np.array([s[State.X], s[State.Y], 0.0])
    arm = sc.ARM_LENGTH_LMOT * params.l_mot
    Rt = _mat(r.top.wxyz)
    for i, prop in enumerate(r.props):
        e = sc.PROP_ARM_PENDULUM[i]
        want = model_to_viewer(X + L @ (arm * e + np.array([0.0, 0.0, -(params.l + params.l_mot)])))
        got = r.top.position + Rt @ prop.position
        assert np.allclose(got, want, atol=1e-9)
        normal = Rt @ _mat(prop.wxyz)[:, 2]  # the disk's axis points outward along the arm
        assert np.allclose(normal, rot_to_viewer(L) @ model_to_viewer(e), atol=1e-9)


def test_arrows_and_trail(server, params):
    r = _robot(server, params)
    s = equilibrium_state(params)
    s[[State.XDOT, State.YDOT]] = 0.3, -0.2
    refs = np.array([0.0, 0.0, 0.0, 0.5, 0.1])
    for k in range(201):  # 2 s at 100 Hz
        s[State.X], s[State.Y] = 0.3 * k * 0.01, -0.2 * k * 0.01
        r.update(s, refs, t=k * 0.01)
    start, end = r.vel.points[0]
    assert np.allclose(end - start, model_to_viewer((0.3, -0.2, 0.0)) * sc.ARROW_SECONDS, atol=1e-6)
    assert np.allclose(start[:2], model_to_viewer((s[State.X], s[State.Y], 0.0))[:2], atol=1e-6)
    assert start[2] > sc.floor_z(params)
    rs, re = r.vel_ref.points[0]
    assert np.allclose(re - rs, model_to_viewer((0.5, 0.1, 0.0)) * sc.ARROW_SECONDS, atol=1e-6)
    assert r.vel.visible and r.vel_ref.visible
    r.update(s, None, t=2.01)
    assert not r.vel_ref.visible
    r.update(s, np.zeros(5), t=2.02)  # no commanded speed: parked under the deck, not hidden
    ps, pe = r.vel_ref.points[0]
    assert r.vel_ref.visible and np.linalg.norm(pe - ps) <= sc.PARKED_LENGTH + 1e-12
    # the trail samples at 10 Hz
    tp = r.trail_points()
    assert len(tp) == 21 and np.allclose(np.diff(tp[:, 0]), sc.TRAIL_PERIOD, atol=1e-6)
    assert r.trail.points.shape == (20, 2, 3)
    # keeps only the last TRAIL_SECONDS, newest darkest (fading to the white background)
    for k in range(1, 151):
        r.update(s, t=2.0 + 0.1 * k)
    tp = r.trail_points()
    assert tp[-1, 0] - tp[0, 0] <= sc.TRAIL_SECONDS + 1e-9 and len(tp) >= 100
    c = r.trail.colors.astype(float)
    assert c[0, 0].sum() > c[-1, 1].sum()
    assert np.allclose(c[-1, 1], sc.COLORS["trail"], atol=1)


def test_ghost_opacity_and_colour(server, params):
    ghost = _robot(server, params, opacity=0.4, color=(180, 90, 200))
    assert ghost.meshes
    for h in ghost.meshes:
        assert h.opacity is not None and h.opacity <= 0.4 + 1e-12
    structural = [h for h in ghost.meshes if h not in ghost.disks]
    assert all(math.isclose(h.opacity, 0.4) for h in structural)
    assert all(h.color == (180, 90, 200) for h in structural)
    main = _robot(server, params)
    assert all(h.opacity is None for h in main.meshes if h not in main.disks)
    with pytest.raises(ValueError):
        _robot(server, params, opacity=0.0)


def test_updates_never_create_nodes(server, params):
    r = _robot(server, params)
    before = viser_private.scene_node_names(server)
    s = _tilted(params)
    for k in range(20):
        r.update(s, np.zeros(5), t=0.05 * k)
    r.update_measured(np.zeros(5), np.zeros(2), np.full(8, params.u_nom), t=2.0)
    assert viser_private.scene_node_names(server) == before


def test_update_measured(server, params):
    r = _robot(server, params)
    r.update(equilibrium_state(params), t=0.0)
    y = np.array([0.05, -0.03, 0.4, 0.2, 0.1])
    pos = np.array([1.0, -0.5])
    a0 = r.prop_angle.copy()
    r.update_measured(y, pos, t=0.1)  # no motor commands: blades still
    assert np.array_equal(r.prop_angle, a0)
    want = model_to_viewer(mast_top(0.05, -0.03, 0.4, 1.0, -0.5, params.l))
    assert np.max(np.abs(r.top.position - want)) < TOL
    assert r.disks[0].color == sc.PROP_COLOR_UNKNOWN
    motors = np.array([params.u_nom] * 4 + [0.0] * 4)
    r.update_measured(y, pos, motors, t=0.2)
    assert np.all(r.prop_angle != a0)
    assert math.isclose(r.state[State.OMEGA1], r.omega_nom, rel_tol=1e-12)
    with pytest.raises(ValueError):
        r.update(np.zeros(N_STATE - 1))


# ------------------------------------------------------------------------------- browser
def _png_pixels(data: bytes) -> np.ndarray:
    """Decode an 8-bit RGB/RGBA PNG (what Chromium's screenshots are) into (H, W, C) uint8."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, width = 8, b"", 0
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if kind == b"IHDR":
            width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            assert depth == 8 and ctype in (2, 6) and interlace == 0
            ch = 3 if ctype == 2 else 4
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(height, 1 + width * ch)
    out = np.zeros((height, width * ch), dtype=np.int32)
    prev = np.zeros(width * ch, dtype=np.int32)
    for r in range(height):
        f, line = raw[r, 0], raw[r, 1:].astype(np.int32)
        cur = np.zeros_like(line)
        if f == 0:
            cur = line
        elif f == 2:
            cur = (line + prev) & 255
        else:  # sub, average, Paeth: left-to-right dependency
            for i in range(width * ch):
                a = cur[i - ch] if i >= ch else 0
                b, c = prev[i], (prev[i - ch] if i >= ch else 0)
                if f == 1:
                    pred = a
                elif f == 3:
                    pred = (a + b) // 2
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[i] = (line[i] + pred) & 255
        out[r] = cur
        prev = cur
    return out.reshape(height, width, ch).astype(np.uint8)


@pytest.mark.browser
def test_scene_screenshot(params, artifacts):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not Path(br.CHROMIUM).exists():
        pytest.fail("Debian's chromium is not installed (./dev test installs it)")
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        position, look_at = sc.initial_camera_pose(params)
        server.initial_camera.position = position
        server.initial_camera.look_at = look_at
        add_environment(server.scene, params, light=True)
        robot = RobotScene(server.scene, params, light=True)
        s = equilibrium_state(params, psi=math.radians(30.0))
        s[State.PHI], s[State.THETA] = math.radians(8.0), math.radians(-5.0)
        s[State.OMEGA1:State.OMEGA4 + 1] = (0.0, 0.6, 1.0, 1.6)
        s[State.OMEGA1:State.OMEGA4 + 1] *= robot.omega_nom
        s[State.ALPHA1:State.ALPHA4 + 1] = (0.0, 0.4, 0.8, 1.2)
        s[[State.XDOT, State.YDOT]] = 0.45, 0.2
        refs = np.array([0.0, 0.0, math.radians(30.0), 0.6, -0.1])
        with server.atomic():
            for k in range(41):  # a curved path for the trail, ending at the origin
                tk = -4.0 + 0.1 * k
                tr = s.copy()
                tr[State.X], tr[State.Y] = 0.45 * tk, 0.3 * math.sin(0.8 * tk)
                robot.update(tr, refs, t=tk)
        shots = []
        with sync_api.sync_playwright() as pw:
            browser = br.launch(pw)
            try:
                page = browser.new_page(viewport={"width": 900, "height": 760})
                page.goto(f"http://127.0.0.1:{server.get_port()}/")
                page.wait_for_selector("canvas", timeout=30_000)
                page.wait_for_timeout(3000)
                # viser has a 0x0 helper canvas besides the WebGL one: take the largest
                size = page.evaluate("() => Array.from(document.querySelectorAll('canvas'))"
                                     ".map(c => [c.width, c.height])"
                                     ".sort((a, b) => b[0] * b[1] - a[0] * a[1])[0]")
                assert size[0] > 100 and size[1] > 100
                path = artifacts / "scene.png"
                page.screenshot(path=str(path))
                shots.append(path)
                # two more views: close to the quadrotor cross, and from above
                clients = list(server.get_clients().values())
                assert clients, "the page did not connect"
                cam = clients[0].camera
                top = np.array(robot.top.position)
                views = (("scene-top.png", top + (0.75, -0.6, 0.3), top),
                         ("scene-above.png", (0.05, -0.6, 3.2), (0.0, 0.0, 0.0)))
                for name, pos, look in views:
                    with clients[0].atomic():
                        cam.position = pos
                        cam.look_at = look
                    page.wait_for_timeout(1500)
                    p = artifacts / name
                    page.screenshot(path=str(p))
                    shots.append(p)
                # follow_camera keeps the offset and moves the look-at to the cart
                offset = np.array(cam.position) - np.array(cam.look_at)
                s2 = s.copy()
                s2[State.X], s2[State.Y] = 1.0, 2.0
                follow_camera(clients[0], s2)
                assert np.allclose(np.array(cam.look_at)[:2], (1.0, -2.0))
                assert np.allclose(np.array(cam.position) - np.array(cam.look_at), offset)
            finally:
                browser.close()
        img = _png_pixels(shots[0].read_bytes())[..., :3].astype(float)
        assert img.std() > 5.0, "the screenshot is a uniform image"
        background = np.all(img > 235, axis=-1)
        assert background.mean() < 0.995, "nothing but background was drawn"
        # the propeller colours are on screen: something green (nominal) and red (fast)
        green = (img[..., 1] > img[..., 0] + 40) & (img[..., 1] > img[..., 2] + 40)
        red = (img[..., 0] > img[..., 1] + 60) & (img[..., 0] > img[..., 2] + 60)
        assert green.sum() > 20 and red.sum() > 20
    finally:
        server.stop()


def test_the_mocap_outline_draws_the_pose_at_the_robots_place(server, params):
    outline = sc.MocapOutline(server.scene, params, name=f"/mocap{next(_counter)}")
    assert not outline.lines.visible
    pose = (1.0, -0.5, 0.0, 0.05, -0.03, 0.4)
    outline.update(pose)
    assert outline.lines.visible
    pts = np.asarray(outline.lines.points)
    centre = model_to_viewer((1.0, -0.5, 0.0))
    rim = pts[:-1].reshape(-1, 3)
    np.testing.assert_allclose(np.linalg.norm(rim - centre, axis=1), params.R_r, atol=1e-6)
    want = model_to_viewer(mast_top(0.05, -0.03, 0.4, 1.0, -0.5, params.l))
    np.testing.assert_allclose(pts[-1, 1], want, atol=1e-6)  # the same mast top as the robot
    outline.update(None)
    assert not outline.lines.visible
