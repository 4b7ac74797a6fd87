"""The pose pipeline on rendered images, against the renderer's ground truth.

Tolerances come from the noise: each error must lie within a few of the fit's own predicted 1σ
plus a model-error allowance (the gamma/blur edge-shift model and the side wall leave up to
~0.1 mm / 0.03° of bias on these renders, measured by benchmarks/pose_accuracy.py), and the
paper method must be beaten where the theory says it is weak (the centre's distance).
"""

import dataclasses

import numpy as np
import pytest

from flangecal.errors import DetectionError, InputError
from flangecal.flange import paper_flange
from flangecal.geometry.transforms import angle_between_deg, invert_transform
from flangecal.sim.poses import default_camera, sample_flange2cam
from flangecal.sim.render import RenderOptions, render_flange
from flangecal.vision import flange_pose
from flangecal.vision.flange_pose import WALL_CONTOUR, estimate_flange_pose, pose_std_deg_mm
from flangecal.vision.observation import FlangeObservation, PreparedEdges, edge_residuals
from flangecal.vision.refine import FitAbandoned


def _errors(est, truth):
    normal = angle_between_deg(est[:3, 2], truth[:3, 2])
    centre = float(np.linalg.norm(est[:3, 3] - truth[:3, 3]))
    rel = invert_transform(truth) @ est
    spin = abs(np.degrees(np.arctan2(rel[1, 0], rel[0, 0])))
    return normal, centre, spin


def _case(seed, thickness, options, camera=None):
    rng = np.random.default_rng(seed)
    camera = camera or default_camera()
    flange = paper_flange(thickness=thickness)
    truth = sample_flange2cam(rng, camera, flange, tilt_deg=(20, 45))
    return camera, flange, truth, render_flange(camera, flange, truth, options, rng)


def _check(pose, truth, bias_normal_deg, bias_centre_mm, bias_spin_deg, k=3.0):
    normal, centre, spin = _errors(pose.flange2cam, truth)
    s = pose.std
    assert normal < k * s["normal_deg"] + bias_normal_deg, (normal, s)
    assert centre < k * s["center_mm"] + bias_centre_mm, (centre, s)
    assert spin < k * s["spin_deg"] + bias_spin_deg, (spin, s)
    return normal, centre, spin


@pytest.mark.parametrize("seed", [3, 4])
def test_thin_plate_refined_against_truth(seed):
    camera, flange, truth, image = _case(seed, 0.0, RenderOptions.realistic())
    pose = estimate_flange_pose(image, camera, flange, "refined", "thin.png")
    _check(pose, truth, 0.02, 0.06, 0.01)
    assert pose.method == "refined" and pose.image == "thin.png" and pose.missing_holes == ()
    assert 0.02 < pose.rms_px < 0.3 and pose.cov6.shape == (6, 6)
    # outputs are consistent with the pose
    np.testing.assert_allclose(pose.normal_cam, pose.flange2cam[:3, 2])
    np.testing.assert_allclose(pose.center_cam_mm, pose.flange2cam[:3, 3])
    assert pose.normal_cam @ pose.center_cam_mm < 0  # the face looks at the camera
    # the paper pose's alternative is the other circle-pose branch: a clearly different normal
    assert angle_between_deg(pose.alternative[:3, 2], truth[:3, 2]) > 5
    paper = estimate_flange_pose(image, camera, flange, "paper", "thin.png")
    assert paper.method == "paper" and np.all(np.isnan(paper.cov6))
    # the paper method's centre suffers from the edge shift; the refined one removes it
    assert _errors(paper.flange2cam, truth)[1] > _errors(pose.flange2cam, truth)[1]


def test_thick_wall_and_wrist():
    camera, flange, truth, image = _case(11, 8.0, RenderOptions.thick())
    pose = estimate_flange_pose(image, camera, flange, "refined")
    _check(pose, truth, 0.04, 0.1, 0.015)


def test_colour_and_strong_distortion():
    base = default_camera()
    camera = dataclasses.replace(base, dist=np.array([-0.28, 0.12, 6e-4, -4e-4, -0.02]))
    options = dataclasses.replace(RenderOptions.realistic(), color=True)
    camera, flange, truth, image = _case(5, 0.0, options, camera)
    assert image.ndim == 3
    pose = estimate_flange_pose(image, camera, flange, "refined")
    _check(pose, truth, 0.02, 0.06, 0.01)


def test_hidden_bolt_hole():
    camera, flange, truth, _ = _case(6, 0.0, RenderOptions.realistic())
    # the same flange with bolt3 plugged: the render shows four holes
    plugged = dataclasses.replace(flange, holes=tuple(h for h in flange.holes
                                                      if h.name != "bolt3"))
    image = render_flange(camera, plugged, truth, RenderOptions.realistic(),
                          np.random.default_rng(6))
    pose = estimate_flange_pose(image, camera, flange, "refined")
    assert pose.missing_holes == ("bolt3",)
    assert "bolt3" not in [c.name for c in pose.observation.contours]
    _check(pose, truth, 0.03, 0.2, 0.015)


def test_bad_inputs():
    camera, flange, truth, image = _case(3, 0.0, RenderOptions.realistic())
    with pytest.raises(InputError, match="method"):
        estimate_flange_pose(image, camera, flange, "magic")
    with pytest.raises(InputError, match="px"):
        estimate_flange_pose(image[:-10], camera, flange, "refined", "cut.png")
    blank = np.full_like(image, 60)
    with pytest.raises(DetectionError, match="blank.png"):
        estimate_flange_pose(blank, camera, flange, "refined", "blank.png")


def test_pose_std_axes():
    T = np.eye(4)
    T[:3, 3] = [0, 0, 400.0]
    cov = np.diag([1e-6, 4e-6, 9e-6, 0.01, 0.01, 0.04])
    s = pose_std_deg_mm(T, cov)
    # normal = +z: tilt from rotations about x and y, spin about z
    assert s["normal_deg"] == pytest.approx(np.degrees(np.sqrt(5e-6)))
    assert s["spin_deg"] == pytest.approx(np.degrees(3e-3))
    # translation of a left perturbation: δt = −[t]× w + v
    assert s["center_mm"] == pytest.approx(np.sqrt(0.06 + 400.0 ** 2 * 5e-6))
    assert np.isnan(pose_std_deg_mm(T, np.full((6, 6), np.nan))["normal_deg"])


def test_gamma_edge_shift_matches_numerical_profile():
    from scipy.special import ndtr

    from flangecal.vision.flange_pose import gamma_edge_shift

    t = np.linspace(-4, 4, 160001)  # units of σ, bright side at negative t
    for b, a, gamma in [(0.8, 0.15, 1 / 2.2), (0.72, 0.05, 1 / 2.2), (0.5, 0.4, 0.6),
                        (0.3, 0.7, 1 / 2.2), (0.8, 0.1, 1.0)]:
        encoded = (a + (b - a) * (1 - ndtr(t))) ** gamma
        slope = np.abs(np.gradient(encoded, t))
        expected = t[np.argmax(slope)]
        got = gamma_edge_shift(b ** gamma, a ** gamma, gamma)
        assert abs(got - expected) < 1e-3, (b, a, gamma, got, expected)


@pytest.mark.parametrize("ratio", [0.5, 0.77, 0.9, 1.18, 1.6, 2.2, 2.6])
def test_gamma_edge_shift_behind_a_derivative_filter_matches_numerical_profile(ratio):
    """With ``filter_ratio`` the shift is that of the maximum of the *filtered* derivative of
    the encoded step (the filter acts after the gamma curve), checked against a brute-force
    profile: a fine grid, a convolution with a sampled Gaussian, the grid maximum refined by a
    parabola; a "dark" side that is brighter mirrors the shift.  Ratios on and between the
    tables' steps, up to the largest the pipeline can reach (1.3 px filter over 0.5 px blur)."""
    from scipy.signal import fftconvolve
    from scipy.special import ndtr

    from flangecal.vision.flange_pose import gamma_edge_shift

    dt = 0.002
    t = np.arange(-14.0, 14.0, dt)  # units of the blur σ, bright side at negative t
    k = np.arange(-6 * ratio, 6 * ratio + dt / 2, dt)
    kernel = np.exp(-0.5 * (k / ratio) ** 2)
    kernel /= kernel.sum()
    for b, a, gamma in [(0.8, 0.15, 1 / 2.2), (0.72, 0.05, 1 / 2.2), (0.5, 0.4, 0.6),
                        (0.3, 0.7, 1 / 2.2), (0.9, 0.002, 1 / 2.4), (0.8, 0.008, 1 / 2.2),
                        (0.8, 0.1, 1.0)]:
        encoded = (a + (b - a) * (1 - ndtr(t))) ** gamma
        slope = np.abs(np.gradient(fftconvolve(encoded, kernel, mode="same"), dt))
        inner = np.abs(t) < 5
        i = np.nonzero(inner)[0][np.argmax(slope[inner])]
        y0, y1, y2 = slope[i - 1], slope[i], slope[i + 1]
        expected = t[i] + 0.5 * dt * (y0 - y2) / (y0 - 2 * y1 + y2)
        got = float(gamma_edge_shift(b ** gamma, a ** gamma, gamma, filter_ratio=ratio))
        assert abs(got - expected) < 2e-4, (b, a, gamma, ratio, got, expected)
    # the filter moves the maximum back towards the step, more at high contrast
    plain = gamma_edge_shift(np.array([0.72, 0.72]) ** 0.45, np.array([0.22, 0.05]) ** 0.45,
                             0.45)
    filtered = gamma_edge_shift(np.array([0.72, 0.72]) ** 0.45,
                                np.array([0.22, 0.05]) ** 0.45, 0.45, filter_ratio=ratio)
    assert np.all(filtered < plain)


def test_gamma_edge_shift_is_the_root_of_its_equation():
    """The Newton solution equals a bracketing root (brentq) of u = (1−γ)(1−ρ)φ(u)/D(u) over
    dark/bright ratios from 0.01 to 2 (the "dark" side brighter gives u < 0)."""
    from scipy.optimize import brentq
    from scipy.special import ndtr

    from flangecal.vision.flange_pose import gamma_edge_shift

    gamma = 1 / 2.2
    bright = np.full(9, 200.0)
    dark = bright * np.array([0.01, 0.05, 0.1, 0.3, 0.6, 0.9, 1.0, 1.3, 2.0])
    got = gamma_edge_shift(bright, dark, gamma)
    for b, a, u in zip(bright, dark, got):
        rho = (a / b) ** (1 / gamma)

        def g(x, rho=rho):
            phi = np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi)
            return x - (1 - gamma) * (1 - rho) * phi / (rho + (1 - rho) * (1 - ndtr(x)))

        root = brentq(g, -5.0, 5.0, xtol=1e-14)
        assert abs(u - root) < 1e-10, (a / b, u, root)


def test_undecided_paper_choice_is_settled_by_the_refined_fit(monkeypatch):
    """When the paper's tests cannot choose, both branches are refined and the better kept —
    even if the forced paper choice is the wrong branch."""
    import flangecal.vision.flange_pose as fp_module
    from flangecal.vision.paper_method import paper_flange_pose

    camera, flange, truth, image = _case(4, 0.0, RenderOptions.realistic())
    calls = []

    def undecided(conics, flange, **kwargs):
        calls.append(kwargs)
        if not kwargs:
            raise DetectionError("paper flange pose: the |OO1| test cannot tell the two "
                                 "solutions apart.")
        good = paper_flange_pose(conics, flange, **kwargs)
        # hand the refined stage the wrong branch first
        return dataclasses.replace(good, flange2cam=good.alternative, alternative=good.flange2cam)

    monkeypatch.setattr(fp_module, "paper_flange_pose", undecided)
    pose = estimate_flange_pose(image, camera, flange, "refined")
    assert calls == [{}, {"ambiguity_mm": 0.0}]
    _check(pose, truth, 0.02, 0.06, 0.01)
    assert angle_between_deg(pose.alternative[:3, 2], truth[:3, 2]) > 5
    with pytest.raises(DetectionError, match="cannot tell"):
        estimate_flange_pose(image, camera, flange, "paper")


@pytest.mark.parametrize("selection", ["pin_distance", "all_holes"])
def test_decisive_wrong_paper_branch_is_caught_by_the_holes(monkeypatch, selection):
    """A decisive paper test (pin distance or all holes) settles the branch without fitting
    the other one; should it pick the wrong branch of a clearly tilted view, the refined holes
    disagree with it and the other branch is fitted and kept."""
    import flangecal.vision.flange_pose as fp_module
    from flangecal.vision.paper_method import paper_flange_pose

    camera, flange, truth, image = _case(4, 8.0, RenderOptions.thick())
    chosen = []

    def wrong(conics, flange, **kwargs):
        good = paper_flange_pose(conics, flange, **kwargs)
        assert angle_between_deg(good.flange2cam[:3, 2], good.alternative[:3, 2]) > 25
        chosen.append(good.flange2cam)
        return dataclasses.replace(good, flange2cam=good.alternative,
                                   alternative=good.flange2cam, selection=selection)

    monkeypatch.setattr(fp_module, "paper_flange_pose", wrong)
    first_passes = []
    real_first_pass = fp_module._first_pass

    def counted(*args, **kwargs):
        first_passes.append(args[5])
        return real_first_pass(*args, **kwargs)

    monkeypatch.setattr(fp_module, "_first_pass", counted)
    pose = estimate_flange_pose(image, camera, flange, "refined")
    # the wrong branch alone was fitted first (no both-branch comparison), then the right one
    assert len(first_passes) == 2
    assert angle_between_deg(first_passes[0][:3, 2], chosen[0][:3, 2]) > 25
    assert angle_between_deg(first_passes[1][:3, 2], chosen[0][:3, 2]) < 1e-9
    _check(pose, truth, 0.03, 0.12, 0.02)
    assert angle_between_deg(pose.alternative[:3, 2], truth[:3, 2]) > 25


def test_confident_wrong_branch_near_frontal_view_is_corrected():
    """A near-frontal thick-flange view (tilt ≈ 6°, 1024×768) where the paper's pin-distance
    test confidently picks the wrong circle-pose branch (≈ 12.6° normal error): the two
    branches are close, so both are refined and the right one is kept."""
    camera, flange = default_camera(1024, 768), paper_flange(thickness=8.0)
    truth = np.array([[-0.42405027508717624, -0.88187228309282284, 0.20611317403587309,
                       -91.599738750129617],
                      [-0.90329100164804133, 0.42822824772198209, -0.026190345447108770,
                       -41.751234539009964],
                      [-0.065166943615366346, -0.19728619861919550, -0.97817760416716704,
                       481.03273044318649],
                      [0.0, 0.0, 0.0, 1.0]])
    image = render_flange(camera, flange, truth, RenderOptions.thick(), np.random.default_rng(0))
    pose = estimate_flange_pose(image, camera, flange, "refined")
    assert pose.paper.selection == "pin_distance" and not pose.paper.ambiguous
    assert angle_between_deg(pose.paper.flange2cam[:3, 2], truth[:3, 2]) > 5
    # the near-frontal normal is weak: 1σ ≈ 0.3° here; the wrong branch is 12° away
    normal_err = angle_between_deg(pose.normal_cam, truth[:3, 2])
    assert normal_err < 4 * pose.std["normal_deg"] and normal_err < 1.5, normal_err
    assert np.linalg.norm(pose.center_cam_mm - truth[:3, 3]) < 1.0


def _paper_undecided(monkeypatch):
    """Make the paper stage report its choice as undecided (as when neither its pin-distance
    nor its all-holes test is decisive), so that both branches are fitted and compared."""
    from flangecal.vision.paper_method import paper_flange_pose

    def undecided(conics, flange, **kwargs):
        return dataclasses.replace(paper_flange_pose(conics, flange, **kwargs),
                                   selection="equivalent", ambiguous=True)

    monkeypatch.setattr(flange_pose, "paper_flange_pose", undecided)


def test_losing_branch_stopped_after_its_warm_up_gives_the_same_pose(monkeypatch):
    """A 21°-tilted thick flange with the paper's choice undecided (both circle-pose branches
    fitted): the other branch's warm-up
    already scores far worse than the first branch's fit, so its first pass stops there, and
    the pose is bit for bit the one of the full comparison (early stop disabled)."""
    camera, flange = default_camera(1280, 960), paper_flange(thickness=8.0)
    rng = np.random.default_rng([1, 2])
    truth = sample_flange2cam(rng, camera, flange)
    image = render_flange(camera, flange, truth, RenderOptions.thick(), rng)
    refine = flange_pose.refine_flange_pose
    abandoned = []

    def counting(*args, **kwargs):
        try:
            return refine(*args, **kwargs)
        except FitAbandoned as exc:
            abandoned.append(exc.score)
            raise

    _paper_undecided(monkeypatch)
    monkeypatch.setattr(flange_pose, "refine_flange_pose", counting)
    pose = estimate_flange_pose(image, camera, flange)
    assert len(abandoned) == 1
    # without the early stop (a floor so low that no warm-up score reaches the threshold)
    monkeypatch.setattr(flange_pose, "WARMUP_SCORE_FLOOR", 1e-12)
    full = estimate_flange_pose(image, camera, flange)
    assert len(abandoned) == 1
    assert np.array_equal(pose.flange2cam, full.flange2cam)
    assert np.array_equal(pose.cov6, full.cov6)
    assert np.array_equal(pose.alternative, full.alternative)
    normal, centre, spin = _errors(pose.flange2cam, truth)
    assert normal < 4 * pose.std["normal_deg"] and centre < 4 * pose.std["center_mm"] + 0.1


def test_first_pass_close_call_between_far_branches_is_settled_on_common_points(monkeypatch):
    """A 54°-tilted thick-flange view (1280×960, 316 mm) whose paper choice is right, made
    undecided here (the all-holes test decides it now): the wrong branch's first pass scores slightly better on its own points (its
    searches found the rim and few hole edges), its normal 108° off.  Both tight passes, judged
    on the union of their edge points (the side wall's back rim included), keep the right one."""
    camera, flange = default_camera(1280, 960), paper_flange(thickness=8.0)
    truth = np.array([[0.6828405717964352, -0.5782783891422706, 0.44645588601757513, 53.62389000641498],
                      [-0.7303512141644264, -0.5254740723535035, 0.43642193259822887, 69.12959821620606],
                      [-0.01777237961741357, -0.6240762004236706, -0.7811613396651738, 316.0568073924751],
                      [0.0, 0.0, 0.0, 1.0]])
    rng = np.random.default_rng(5)
    image = render_flange(camera, flange, truth, RenderOptions.thick(), rng)
    _paper_undecided(monkeypatch)
    tight = []
    real_tight_pass = flange_pose._tight_pass
    monkeypatch.setattr(flange_pose, "_tight_pass",
                        lambda *a, **k: tight.append(a[5]) or real_tight_pass(*a, **k))
    pose = estimate_flange_pose(image, camera, flange, "refined")
    # the close call: both branches' tight passes first (normals far apart), then the cross
    # score (a spin or hole check may add passes after it)
    assert len(tight) >= 2
    assert angle_between_deg(tight[0].flange2cam[:3, 2], tight[1].flange2cam[:3, 2]) > 100
    normal_err = angle_between_deg(pose.normal_cam, truth[:3, 2])
    assert normal_err < 5 * pose.std["normal_deg"], normal_err
    assert np.linalg.norm(pose.center_cam_mm - truth[:3, 3]) < 5 * pose.std["center_mm"]
    assert angle_between_deg(pose.alternative[:3, 2], truth[:3, 2]) > 100


def _tilted_thick_case(seed, options):
    camera, flange = default_camera(1024, 768), paper_flange(thickness=8.0)
    rng = np.random.default_rng(seed)
    truth = sample_flange2cam(rng, camera, flange, tilt_deg=(35, 50))
    return camera, flange, truth, render_flange(camera, flange, truth, options, rng)


def test_side_wall_back_rim_is_observed_as_its_own_contour():
    """At 35–50° tilt the side wall shows as a band of > 8 px beside the rim: its back rim
    (z = −thickness, the flange's silhouette there) is a contour of the observation, and its
    edge points lie on the true back rim."""
    camera, flange, truth, image = _tilted_thick_case(2, RenderOptions.thick())
    pose = estimate_flange_pose(image, camera, flange)
    wall = pose.observation.contour(WALL_CONTOUR)
    assert wall.plane_z_mm == -8.0 and wall.bright_inside
    assert np.count_nonzero(wall.inliers) >= 100
    # against the true pose (an independent path): on the back rim, not on the face's rim
    on_back = edge_residuals(truth, FlangeObservation("t", (wall,), np.nan), pose.edge_offset_px)
    assert abs(np.mean(on_back)) < 0.05 and np.sqrt(np.mean(on_back ** 2)) < 0.25
    face = dataclasses.replace(wall, plane_z_mm=0.0)
    on_face = edge_residuals(truth, FlangeObservation("t", (face,), np.nan), pose.edge_offset_px)
    assert np.mean(on_face) > 5.0
    _check(pose, truth, 0.04, 0.1, 0.015)
    # the joint calibration's packed model evaluates the same residuals
    packed = PreparedEdges(pose.observation).residuals(pose.flange2cam, pose.edge_offset_px)
    np.testing.assert_allclose(packed, edge_residuals(pose.flange2cam, pose.observation,
                                                      pose.edge_offset_px), atol=1e-12)


def test_side_wall_contour_that_disagrees_is_dropped(monkeypatch):
    """A side wall 0.5 mm shorter than the flange model says (a chamfer, a worn or wrongly
    specified thickness): its back rim is not where the model puts it, so the contour is
    dropped and the pose comes from the face alone."""
    options = dataclasses.replace(RenderOptions.thick(), thickness=7.5)
    camera, flange, truth, image = _tilted_thick_case(2, options)
    pose = estimate_flange_pose(image, camera, flange)
    assert WALL_CONTOUR not in [c.name for c in pose.observation.contours]
    _check(pose, truth, 0.04, 0.2, 0.015)
    # without the check the contour would be there, mostly rejected
    monkeypatch.setattr(flange_pose, "_check_wall_contour", lambda fit: fit)
    unchecked = estimate_flange_pose(image, camera, flange).observation.contour(WALL_CONTOUR)
    assert np.count_nonzero(unchecked.inliers) < 0.5 * unchecked.n_points


# near-frontal views (tilt 7–8°) whose start was 6–9° off when the side wall renders brighter
# than the face (the wall merges with the rim into one edge at the silhouette)
_BRIGHT_WALL_CASES = [
    (1024, 768, 0, [[0.8027429241339133, 0.5287072255162346, 0.2758123772419582, -49.95468566365037],
                    [0.576043625224978, -0.8071125863650466, -0.12939480193883732, 52.12860786818557],
                    [0.15419967441794336, 0.2627507233444876, -0.9524623445529745, 318.52923290372166]]),
    (1024, 768, 2, [[-0.806963051509659, -0.579670913251703, 0.11310289929155679, -110.17006577447161],
                    [-0.5844695298290716, 0.8113289623282742, -0.011861011285287704, 3.585571817917713],
                    [-0.08488817467470659, -0.0756765962320073, -0.9935124813424007, 420.45006146050787]]),
    (1280, 960, 2, [[0.9288610190614899, 0.05701180165804154, 0.36601483814150765, -116.36412069043563],
                    [0.03037281051459221, -0.9964799205545934, 0.07813616520507559, -70.39080600026558],
                    [0.3691811203860437, -0.06146073871354229, -0.927322963129508, 414.13044352385026]]),
]


@pytest.mark.parametrize("width, height, seed, rows", _BRIGHT_WALL_CASES)
def test_side_wall_brighter_than_the_face_near_frontal(width, height, seed, rows):
    """An 8 mm side wall brighter than the face (0.85 against 0.72) in a near-frontal view: the
    rim's start conic follows the silhouette and the paper pose is > 4° off in tilt; the
    hole pattern's own pose restarts the first pass, and the refined pose is within 5σ of the
    truth with the right pin (before: 5–14° off with a σ of 1–1.7°)."""
    camera, flange = default_camera(width, height), paper_flange(thickness=8.0)
    truth = np.vstack([np.array(rows), [0.0, 0.0, 0.0, 1.0]])
    options = dataclasses.replace(RenderOptions.thick(), wall_level=0.85, wall_shading=0.3)
    image = render_flange(camera, flange, truth, options, np.random.default_rng(seed))
    pose = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(pose.paper.flange2cam[:3, 2], truth[:3, 2]) > 4.0
    normal, centre, _ = _errors(pose.flange2cam, truth)
    assert angle_between_deg(pose.flange2cam[:3, 0], truth[:3, 0]) < 30.0  # the right pin
    # a frontal view's normal σ is 0.1–0.3° here: 5σ, and never the degrees of the wrong basin
    assert normal < 5 * pose.std["normal_deg"] and normal < 1.0, (normal, pose.std)
    assert centre < 5 * pose.std["center_mm"], (centre, pose.std)


#: A shot of the `free` cell, `hard` image level, seed 0 of benchmarks/calibration_accuracy.py
#: (shot 7: 316 mm, 30° tilt): the paper stage's spin starts ≈ 3.3° off and, before the spin
#: re-search, the refined fit stayed 4° off with a reported 1σ of 0.05° (≈ 70σ) in half of the
#: noise draws (rng 0, 1, 2, 4, 9 of 0–9).
_SPIN_LOCK_TRUTH = np.array([
    [0.49692688191383921, 0.73806872599216533, -0.45641891913426536, -54.140356147469390],
    [0.86667723545363828, -0.44875518548170751, 0.21792052002901724, 31.927454940036682],
    [-0.043980036128090927, -0.50385845156708475, -0.86266587808177031, 310.00350131506502],
    [0.0, 0.0, 0.0, 1.0]])


def _hard_options():
    # the `hard` image level of benchmarks/calibration_accuracy.py
    thick = RenderOptions.thick()
    return dataclasses.replace(thick, read_noise=2.0 * thick.read_noise,
                               shot_noise=thick.shot_noise / 2.0,
                               blur_sigma_px=1.15 * thick.blur_sigma_px)


@pytest.mark.parametrize("noise_seed", [0, 1])
def test_spin_locked_off_by_the_start_is_recovered(noise_seed, monkeypatch):
    """The holes' edges, correlated over ±10° of spin, pull the fit out of a spin that the
    start put 3–4° off; without that re-search the pose is confidently wrong."""
    camera, flange = default_camera(), paper_flange(thickness=8.0)
    truth = _SPIN_LOCK_TRUTH
    image = render_flange(camera, flange, truth, _hard_options(),
                          np.random.default_rng(noise_seed))
    pose = estimate_flange_pose(image, camera, flange)
    assert not pose.holes_found_rim_first  # the spin check did it, not the second opinion
    normal, centre, spin = _errors(pose.flange2cam, truth)
    # 4σ: a consistent pose; the failure is ≈ 70σ
    assert spin < 4 * pose.std["spin_deg"] and spin < 0.1, (spin, pose.std)
    assert normal < 4 * pose.std["normal_deg"] + 0.04 and centre < 4 * pose.std["center_mm"] + 0.1
    # without the re-search the holes' check refuses the locked pose, and the rim-first
    # detection's second opinion finds the spin instead ...
    monkeypatch.setattr(flange_pose, "_check_spin", lambda *args: args[5])
    second = estimate_flange_pose(image, camera, flange)
    assert second.rim_first_second_opinion
    assert _errors(second.flange2cam, truth)[2] < 0.1
    # ... without which the image is refused ...
    def refuse(*args, **kwargs):
        raise DetectionError("off")
    monkeypatch.setattr(flange_pose, "detect_rim_first", refuse)
    with pytest.raises(DetectionError, match="does not explain the bolt holes"):
        estimate_flange_pose(image, camera, flange)
    # ... which, without that check too, is confidently wrong (the test's ability to fail)
    monkeypatch.setattr(flange_pose, "_check_holes", lambda *args: (args[5], args[6]))
    locked = estimate_flange_pose(image, camera, flange)
    locked_spin = _errors(locked.flange2cam, truth)[2]
    assert locked_spin > 2.0 and locked_spin > 30 * locked.std["spin_deg"]


@pytest.mark.parametrize("offset_deg", [-6.0, 4.0, 0.0])
def test_spin_scan_finds_the_holes(offset_deg):
    """From the true pose spun by a few degrees, the scan returns the spin back to the truth
    (to a fraction of the 1-px step at the holes), whatever the sign."""
    camera, flange, truth, image = _case(5, 8.0, RenderOptions.thick())
    start = flange_pose._spun(truth, np.radians(offset_deg))
    names = ["outer"] + [h.name for h in flange.holes]
    spin, px_per_rad = flange_pose._spin_scan(image.astype(np.float64), camera, flange, start,
                                              names)
    assert px_per_rad > 50
    # within 0.3 px at the holes of the true spin
    assert abs(np.degrees(spin) + offset_deg) * np.radians(1) * px_per_rad < 0.3, spin


def test_a_false_spin_proposal_does_not_move_a_right_pose(monkeypatch):
    """When the spin scan wrongly claims the holes 5° away, the refit from there returns to the
    right spin (or is not kept): the pose stays right and passes the holes' check."""
    camera, flange, truth, image = _case(5, 8.0, RenderOptions.thick())
    reference = estimate_flange_pose(image, camera, flange)
    monkeypatch.setattr(flange_pose, "_spin_scan", lambda *a, **k: (np.radians(5.0), 100.0))
    pose = estimate_flange_pose(image, camera, flange)
    _, _, spin = _errors(pose.flange2cam, truth)
    assert spin < 4 * reference.std["spin_deg"], (spin, reference.std)


def test_wrong_branch_kept_by_the_fit_score_is_caught_by_the_holes(monkeypatch):
    """A 54°-tilted thick flange at 333 mm, `hard` noise (pose-accuracy sampler, seed
    (46, 1280)): the paper stage's branch is right, its choice is made undecided here so that
    both branches are fitted.  Before the
    edge-offset model followed the edge filter (docs/pose.md, step 6) the first pass's score
    kept the other one (normal 93° off, reported 1σ 0.04°), whose rim fits as well; now it
    keeps the right one, so the comparison is forced here to prefer the wrong branch.  The
    holes' edges are 2–9 px from where that pose puts them: the other branch is fitted and
    kept."""
    camera, flange = default_camera(1280, 960), paper_flange(thickness=8.0)
    rng = np.random.default_rng([46, 1280])
    truth = sample_flange2cam(rng, camera, flange)
    image = render_flange(camera, flange, truth, _hard_options(), rng)
    _paper_undecided(monkeypatch)
    pose = estimate_flange_pose(image, camera, flange)
    normal, centre, spin = _errors(pose.flange2cam, truth)
    assert normal < 4 * pose.std["normal_deg"] + 0.04, (normal, pose.std)
    assert spin < 4 * pose.std["spin_deg"] and centre < 4 * pose.std["center_mm"] + 0.1
    assert angle_between_deg(pose.alternative[:3, 2], truth[:3, 2]) > 45
    # the first pass decides the branch, on a score that prefers the wrong one ...
    monkeypatch.setattr(flange_pose, "BRANCH_CLEAR_RATIO", 0.0)
    monkeypatch.setattr(flange_pose, "_fit_score", lambda fit: 1.0 / (
        1.0 + angle_between_deg(fit.flange2cam[:3, 2], truth[:3, 2])))
    caught = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(caught.normal_cam, truth[:3, 2]) < 4 * pose.std["normal_deg"] + 0.04
    assert angle_between_deg(caught.alternative[:3, 2], truth[:3, 2]) > 45
    # ... and it is the per-hole check that catches it
    monkeypatch.setattr(flange_pose, "_check_holes", lambda *args: (args[5], args[6]))
    unchecked = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(unchecked.normal_cam, truth[:3, 2]) > 45


def test_hole_shifts_measure_a_displaced_pose():
    """From the true pose spun by 1.5° (holes 2–3 px off), each hole's measured shift is its
    displacement between the two poses' projections (an independent path: the projection)."""
    camera, flange, truth, image = _case(5, 8.0, RenderOptions.thick())
    start = flange_pose._spun(truth, np.radians(1.5))
    names = ["outer"] + [h.name for h in flange.holes]
    holes, shifts = flange_pose._hole_shifts(image.astype(np.float64), camera, flange, start,
                                             names)
    centres = {h.name: np.array([h.x, h.y, 0.0]) for h in flange.holes}
    for name, shift in zip(holes, shifts):
        expected = (camera.project((truth @ np.append(centres[name], 1.0))[None, :3])
                    - camera.project((start @ np.append(centres[name], 1.0))[None, :3]))[0]
        assert np.linalg.norm(expected) > 1.5
        assert np.linalg.norm(shift - expected) < 0.3, (name, shift, expected)
    # at the true pose no hole is misplaced
    _, at_truth = flange_pose._hole_shifts(image.astype(np.float64), camera, flange, truth, names)
    assert np.all(np.linalg.norm(at_truth, axis=1) < 0.3)


@pytest.mark.parametrize("filter_px", [1.0, 1.3])
def test_edge_width_model_matches_a_numerical_profile_and_inverts(filter_px):
    """The width the edge finder measures (log-parabola of the filtered derivative at the peak
    and ±1 px) on a blurred step after a gamma curve, against a brute-force profile (fine grid,
    sampled Gaussians); a linear camera gives √(blur² + filter²); the inversion returns the
    blur."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.special import ndtr

    dx = 0.002
    x = np.arange(-25.0, 25.0, dx)
    for blur, rho, gamma in [(0.6, 0.05, 1 / 2.2), (0.9, 0.15, 1 / 2.2), (1.2, 0.3, 1 / 2.2),
                             (1.0, 0.1, 1 / 2.0), (1.0, 0.1, 1.0)]:
        encoded = (rho + (1 - rho) * (1 - ndtr(x / blur))) ** gamma
        slope = -gaussian_filter1d(encoded, filter_px / dx, order=1) / dx
        i = int(np.argmax(slope))
        peak = x[i] + 0.5 * dx * (slope[i - 1] - slope[i + 1]) / (
            slope[i - 1] - 2 * slope[i] + slope[i + 1])
        s_minus, s_0, s_plus = np.interp(peak + np.array([-1.0, 0.0, 1.0]), x, slope)
        expected = np.sqrt(-1.0 / np.log(s_minus * s_plus / s_0 ** 2))
        got = flange_pose._edge_width_px(rho, blur, filter_px, gamma)
        assert got == pytest.approx(expected, abs=1e-3), (blur, rho, gamma)
        if gamma == 1.0:
            assert got == pytest.approx(np.hypot(blur, filter_px), abs=1e-3)
        elif gamma < 0.5 and rho < 0.2:
            assert got > np.hypot(blur, filter_px) * 1.01  # the gamma curve widens it
        if gamma == flange_pose.NOMINAL_GAMMA:
            assert flange_pose._blur_from_width(got, filter_px, rho) == pytest.approx(blur,
                                                                                      abs=1e-3)
    assert flange_pose._blur_from_width(0.1, filter_px, 0.1) == \
        flange_pose.MIN_PRE_FILTER_BLUR_PX  # narrower than any blur gives: the floor
    assert np.isnan(flange_pose._blur_from_width(2.0, filter_px, 1.0))  # no edge


@pytest.mark.parametrize("blur", [0.6, 1.0, 1.5])
def test_blur_and_predicted_edge_offset_on_renders(blur):
    """sim.render blurs by ``blur_sigma_px`` after integrating over the pixel (a further
    1/12 px² of variance) and encodes with γ 1/2.2: the blur measured from the rim's width is
    within 3 % of that, and the edge offset it predicts within 0.02 px of the fitted one
    (the bores are dark, so the fitted offset is right: the range is unbiased, see
    test_range_unbiased_on_noise_free_gamma_renders)."""
    camera, flange, truth, image = _case(7, 0.0, RenderOptions(blur_sigma_px=blur,
                                                               gamma=1 / 2.2))
    pose = estimate_flange_pose(image, camera, flange)
    assert pose.observation.blur_sigma_px == pytest.approx(np.hypot(blur, 12 ** -0.5),
                                                           rel=0.03)
    assert flange_pose.predicted_edge_offset_px(pose.observation) == \
        pytest.approx(pose.edge_offset_px, abs=0.02)
    assert not pose.edge_offset_held


def test_the_noise_tells_a_gamma_encoded_camera_from_a_linear_one():
    """Shot noise grows as √L in a linear camera; a gamma curve compresses it on the bright
    face: the face-to-background noise ratio is below 1 for γ 1/2.2 and well above for γ 1
    (with sim.render's turning marks too), and the residuals of plain noise are white."""
    names = ["outer"] + [h.name for h in paper_flange().holes]
    base = dict(shot_noise=4000.0, read_noise=1.5, blur_sigma_px=1.0)
    for gamma, response in ((1 / 2.2, "gamma"), (1.0, "linear")):
        for seed, texture in ((2, 0.0), (3, 0.05)):
            camera, flange, truth, image = _case(seed, 0.0, RenderOptions(
                gamma=gamma, face_texture=texture, **base))
            gray = image.astype(np.float64)
            face, back = flange_pose._region_noise(gray, camera, flange, names, truth)
            ratio = face[0] / back[0]
            assert (ratio < 0.9) if response == "gamma" else (ratio > 1.3), (gamma, ratio)
            assert max(face[2], back[2]) < 1.1  # white
            assert flange_pose._camera_response(gray, camera, flange, names,
                                                truth) == response
        # a side wall and a wrist beside the rim: the background band is taken beyond the
        # wall's back rim, where it is plain again
        camera, flange, truth, image = _case(4, 8.0, dataclasses.replace(RenderOptions.thick(),
                                                                          gamma=gamma))
        assert flange_pose._camera_response(image.astype(np.float64), camera, flange, names,
                                            truth) == response


@pytest.mark.parametrize("case", ["clipped face", "read-noise-limited linear",
                                  "shot-noise-limited gamma 1/1.8", "low contrast",
                                  "textured background"])
def test_the_response_is_not_guessed_where_the_noise_cannot_tell(case):
    """Where a linear and a gamma-encoded camera could show the same noise ratio, or where the
    noise cannot be read, the response is None (the lit-bores refit then leaves the offset
    free) — never the wrong one."""
    names = ["outer"] + [h.name for h in paper_flange().holes]
    options = {
        # a face at full scale has no noise left to measure
        "clipped face": RenderOptions(gamma=1 / 2.2, face_level=1.0, shot_noise=4000.0,
                                      read_noise=1.5),
        # read noise alone: the same σ at every level, ratio ≈ 1 (measured 1.07–1.13)
        "read-noise-limited linear": RenderOptions(gamma=1.0, shot_noise=20000.0,
                                                   read_noise=3.0),
        # shot noise alone through E = L^0.56: (L_f/L_b)^0.06 ≈ 1.1, as a dim linear camera
        "shot-noise-limited gamma 1/1.8": RenderOptions(gamma=1 / 1.8, shot_noise=10000.0,
                                                        read_noise=0.1),
        "low contrast": RenderOptions(gamma=1.0, face_level=0.3, background_level=0.25,
                                      shot_noise=4000.0, read_noise=1.5),
    }
    camera, flange, truth, image = _case(2, 0.0, options.get(case, RenderOptions(
        gamma=1.0, shot_noise=4000.0, read_noise=1.5)))
    gray = image.astype(np.float64)
    if case == "textured background":
        # fine texture (blurred like everything the lens sees) outside the flange, as strong
        # as the noise: it would pass for background noise and make the linear camera look
        # gamma-encoded; its residuals are not white
        rng = np.random.default_rng(0)
        from scipy.ndimage import gaussian_filter

        texture = gaussian_filter(rng.normal(size=gray.shape), 0.7)
        face, back = flange_pose._region_noise(gray, camera, flange, names, truth)
        gray = gray + 3.0 * back[0] * texture / texture.std() * (gray < 0.8 * back[1] + 0.2
                                                                  * face[1])
        face, back = flange_pose._region_noise(gray, camera, flange, names, truth)
        assert face[0] / back[0] < 0.95 and back[2] > flange_pose.NOISE_WHITENESS_MAX
    assert flange_pose._camera_response(gray, camera, flange, names, truth) is None


def test_dark_bores_keep_the_common_edge_offset():
    """sim.render's bores (dark bottom, wall at 0.28 of full scale) are well below the lit-bore
    ratio at any tilt, so their sizes keep fixing the edge offset (docs/pose.md step 10)."""
    names = ["outer"] + [h.name for h in paper_flange().holes]
    for seed, thickness, options in ((5, 8.0, RenderOptions.thick()),
                                     (3, 0.0, RenderOptions.realistic())):
        camera, flange, truth, image = _case(seed, thickness, options)
        ratio = flange_pose._hole_interior_ratio(image.astype(np.float64), camera, flange,
                                                 names, truth)
        assert 0.2 < ratio < flange_pose.LIT_HOLES_RATIO - 0.05


def test_holes_that_no_branch_explains_fail_the_image(monkeypatch):
    camera, flange, truth, image = _case(5, 8.0, RenderOptions.thick())
    monkeypatch.setattr(flange_pose, "_hole_shifts",
                        lambda *a, **k: (["pin", "bolt1"], np.array([[3.0, 0.0], [0.0, 3.0]])))
    with pytest.raises(DetectionError, match="does not explain the bolt holes"):
        estimate_flange_pose(image, camera, flange, image_name="holes.png")


def test_misplaced_holes_allow_a_common_shift_not_one_beyond_reach(monkeypatch):
    """A shift common to all holes (what a crescent bias does to every hole alike) is not a
    misplacement, also when it takes some holes to the search's reach (the search then looks
    farther); one hole off its neighbours is; a hole beyond the wider reach always is, even
    when every hole points the same way (a pose far off)."""
    names = ["outer", "pin", "bolt1", "bolt2", "bolt3", "bolt4"]
    holes = names[1:]
    reach, wide = flange_pose.HOLE_SHIFT_REACH_PX, flange_pose.HOLE_SHIFT_WIDE_REACH_PX
    looks = []

    def misplaced(shifts):
        def scan(*args):  # the true shifts, as far as the search reaches (like _hole_shifts)
            limit = args[6] if len(args) > 6 else reach
            looks.append(limit)
            return holes, np.clip(np.asarray(shifts, dtype=np.float64), -limit, limit)
        monkeypatch.setattr(flange_pose, "_hole_shifts", scan)
        fit = type("Fit", (), {"flange2cam": np.eye(4), "edge_offset_px": 0.0})()
        looks.clear()
        return flange_pose._misplaced_holes(None, None, None, names, fit)

    assert misplaced([[2.0, 0.5]] * 5) == [] and looks == [reach]
    assert misplaced([[0.1, 0.0], [0.0, 0.1], [2.2, 0.0], [0.0, 0.0], [0.1, 0.1]]) == ["bolt2"]
    # a crescent-like pull of 2.5-4.6 px, every hole the same way: looked at farther, common
    assert misplaced([[0.0, 4.6], [0.1, 4.5], [0.0, 2.5], [-0.2, 2.6], [0.0, 4.6]]) == []
    assert looks == [reach, wide]
    # one hole at the reach, the others elsewhere: no wider look, and it counts
    assert misplaced([[0.0, 4.0], [0.0, 0.1], [0.1, 0.0], [0.0, 0.0], [0.1, 0.1]]) == ["pin"]
    assert looks == [reach]
    # every hole beyond the wider reach alike (a pose far off)
    assert misplaced([[wide + 2.0, -wide - 2.0]] * 5) == holes
    # at the wider reach a hole off the others' common shift still counts
    assert misplaced([[0.0, 5.0], [0.0, 5.0], [0.0, 3.5], [0.0, 3.5], [0.0, 1.8]]) == ["bolt4"]


def test_spin_lock_on_a_standard_thick_view_is_recovered(monkeypatch):
    """Not only on noisy images: image 39 of the thick 1024×768 kind of
    benchmarks/pose_accuracy.py (seed 1; 274 mm, 49° tilt, standard thick render) locked 4° off
    in 4 of 8 noise draws (here rng 2: 4.2°, centre 0.49 mm, reported spin σ 0.03°)."""
    camera, flange = default_camera(1024, 768), paper_flange(thickness=8.0)
    truth = np.array([
        [-0.22240392137672982, 0.61489538814383549, 0.75659775138160124, -52.411806170143656],
        [0.94833182792209880, 0.31655091971531246, 0.021500218076113797, 28.808744959378995],
        [-0.22628132911529411, 0.72228746138004618, -0.65352703327940787, 273.60173257541521],
        [0.0, 0.0, 0.0, 1.0]])
    image = render_flange(camera, flange, truth, RenderOptions.thick(), np.random.default_rng(2))
    pose = estimate_flange_pose(image, camera, flange)
    normal, centre, spin = _errors(pose.flange2cam, truth)
    assert spin < 4 * pose.std["spin_deg"] and centre < 4 * pose.std["center_mm"] + 0.05
    assert normal < 4 * pose.std["normal_deg"] + 0.02
    monkeypatch.setattr(flange_pose, "_check_spin", lambda *args: args[5])
    monkeypatch.setattr(flange_pose, "_check_holes", lambda *args: (args[5], args[6]))
    locked = estimate_flange_pose(image, camera, flange)
    assert _errors(locked.flange2cam, truth)[2] > 30 * locked.std["spin_deg"]


def test_range_unbiased_on_noise_free_gamma_renders():
    """On noise-free gamma-1/2.2 renders the flange's range (distance along the viewing ray)
    has no bias: the edge-offset model follows the derivative filter (docs/pose.md, step 6).
    With the unfiltered model the rim came out ~0.01 px too large against the holes, the
    flange too far: mean range error +0.024 mm on these 16 views (now +0.003 mm; its scatter
    between views is 0.011 mm, so the mean is known to ±0.003 mm)."""
    camera, flange = default_camera(1024, 768), paper_flange(thickness=0.0)
    options = dataclasses.replace(RenderOptions.realistic(), shot_noise=0.0, read_noise=0.0,
                                  face_texture=0.0, clutter=0, highlight=0.0)
    rng = np.random.default_rng(5)
    errors = []
    for _ in range(16):
        truth = sample_flange2cam(rng, camera, flange)
        image = render_flange(camera, flange, truth, options, rng)
        pose = estimate_flange_pose(image, camera, flange)
        ray = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
        errors.append(float((pose.flange2cam[:3, 3] - truth[:3, 3]) @ ray))
    assert abs(np.mean(errors)) < 0.015, errors


def _filter_scales(flange2cam, thickness):
    """{contour name: (filter scales of its samples, wall-near mask)} of the tight pass's
    searches at ``flange2cam`` (fine filter on)."""
    camera, flange = default_camera(1024, 768), paper_flange(thickness=thickness)
    names = ["outer"] + [h.name for h in flange.holes]
    searches = flange_pose._predicted_searches(camera, flange, flange2cam, names, 1.0,
                                               wall_contour=True, fine_filter=True)
    first = flange_pose._predicted_searches(camera, flange, flange2cam, names, 1.0)
    assert all(np.all(s.filter_sigma == flange_pose.EDGE_FILTER_SIGMA_PX)
               for s in first)  # the first pass: the detector's 1 px filter throughout
    return {s.name: s.filter_sigma for s in searches}


def _tilted_pose(tilt_deg, distance_mm=420.0):
    """A pose with the flange on the optical axis, its normal tilted ``tilt_deg`` about x."""
    t = np.radians(tilt_deg)
    R = np.array([[1.0, 0.0, 0.0], [0.0, -np.cos(t), np.sin(t)], [0.0, -np.sin(t), -np.cos(t)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.0, 0.0, distance_mm]
    return T


def test_edge_filter_scale_per_sample():
    """The tight pass searches at 1.3 px except beside a wall that shows (a hole's inner wall,
    the side wall, the back-rim contour: 1.0 px) and on the whole rim of a side-walled flange
    tilted more than 30° (1.0 px); the first pass uses 1.0 px throughout."""
    fine, wall = flange_pose.FINE_FILTER_SIGMA_PX, flange_pose.WALL_FILTER_SIGMA_PX
    for thickness, tilt in [(0.0, 20.0), (0.0, 45.0), (8.0, 20.0), (8.0, 45.0)]:
        T = _tilted_pose(tilt)
        assert angle_between_deg(T[:3, 2], -T[:3, 3]) == pytest.approx(tilt)
        scales = _filter_scales(T, thickness)
        rim = scales["outer"]
        if thickness == 0:
            assert np.all(rim == fine)  # no side wall: the whole rim at the fine scale
        elif tilt < flange_pose.RIM_FINE_MAX_TILT_DEG:
            # the side wall shows on one side only: narrow there, fine where it is hidden
            assert 0.2 < np.mean(rim == wall) < 0.8 and np.all((rim == wall) | (rim == fine))
        else:
            assert np.all(rim == wall)
        for name in ("pin", "bolt1", "bolt2", "bolt3", "bolt4"):
            # each hole's crescent side narrow, its hidden-wall side fine
            hole = scales[name]
            assert 0.1 < np.mean(hole == wall) < 0.9, (thickness, tilt, name)
        if WALL_CONTOUR in scales:
            assert np.all(scales[WALL_CONTOUR] == wall)



def test_a_rim_not_seen_against_a_wrist_as_bright_as_the_face_is_refused(monkeypatch):
    """The wrist body as bright as the face (0.7 against 0.72): the detector finds the holes,
    but the rim edges it is given are noise, and the pose came out 15° off with a stated σ of
    1.3°.  The rim's edge strength where the fit puts it says so."""
    camera = default_camera(1024, 768)
    flange = paper_flange(thickness=8.0)
    truth = np.array([[-0.57821135254, -0.76741565426, -0.27702860029, 81.24185958895],
                      [-0.7922870457, 0.60920368859, -0.03394264329, 31.43508417486],
                      [0.19481496095, 0.19986014961, -0.96026197029, 434.41162733175],
                      [0.0, 0.0, 0.0, 1.0]])
    options = dataclasses.replace(RenderOptions.thick(), wrist_level=0.7)
    image = render_flange(camera, flange, truth, options, np.random.default_rng(5))
    with pytest.raises(DetectionError, match="rim is not visible"):
        estimate_flange_pose(image, camera, flange)
    monkeypatch.setattr(flange_pose, "RIM_MIN_CONTRAST_SIGMAS", 0.0)
    wrong = estimate_flange_pose(image, camera, flange)
    assert angle_between_deg(wrong.flange2cam[:3, 2], truth[:3, 2]) > 5.0


def test_rim_contrast_in_noise_units():
    """An ordinary rim is tens of noise σ; the same view with the background, wall and wrist
    at the face's level is at the noise."""
    camera, flange, truth, image = _case(3, 8.0, RenderOptions.thick())
    gray = image.astype(np.float64)
    det = type("Det", (), {"gray": gray})()
    seen = flange_pose._rim_contrast_sigmas(det, gray, camera, flange, truth)
    assert seen > 3 * flange_pose.RIM_MIN_CONTRAST_SIGMAS
    flat = dataclasses.replace(RenderOptions.thick(), wall_level=0.72, wrist_level=0.72,
                               background_level=0.72, clutter=0, wall_shading=0.0)
    gray = render_flange(camera, flange, truth, flat, np.random.default_rng(0)).astype(float)
    det = type("Det", (), {"gray": gray})()
    assert flange_pose._rim_contrast_sigmas(det, gray, camera, flange, truth) \
        < flange_pose.RIM_MIN_CONTRAST_SIGMAS


def test_clipped_edge_samples_are_found_and_left_out():
    """A bright block at full scale marks clipping; samples whose bright-side probes read
    it are left out, unless they are nearly all of their contour's (then kept and counted)."""
    gray = np.full((120, 120), 100.0)
    gray[40:70, 40:70] = 255.0  # 900 pixels at the clip level
    points = np.column_stack([np.linspace(30, 90, 14), np.full(14, 60.0)])
    bright = np.full((3, 14), 180.0)
    bright[:, :6] = 255.0          # contour A (10 samples): 6 clipped, 4 kept ≥ 25 %
    bright[:, 10:] = 254.0         # contour B (4 samples): all within the margin
    bright[0, 6] = 255.0           # one probe of three alone does not count
    drop, left_out, kept = flange_pose._clipped_edges(gray, points, bright, [10, 4])
    assert drop[0].tolist() == [True] * 6 + [False] * 4 and left_out == [6, 0]
    assert not drop[1].any() and kept == [0, 4]
    # many pixels at a maximum below full scale are a flat (noise-free or quantised) face
    flat = np.where(gray == 255.0, 201.0, gray)
    drop, left_out, kept = flange_pose._clipped_edges(flat, points, bright - 54.0, [10, 4])
    assert not any(d.any() for d in drop) and left_out == [0, 0] and kept == [0, 0]
    # a few pixels at the maximum are an unclipped face's noise, not a clip level
    gray = np.full((120, 120), 100.0)
    gray[50:55, 50:55] = 255.0
    drop, left_out, kept = flange_pose._clipped_edges(gray, points, bright, [10, 4])
    assert not any(d.any() for d in drop) and left_out == [0, 0] and kept == [0, 0]


def test_the_clipped_note_says_what_was_done():
    from types import SimpleNamespace

    def note(fraction, kept, **kw):
        return flange_pose.clipped_note(SimpleNamespace(
            image="a.png", clipped_edge_fraction=fraction, clipped_kept_fraction=kept), **kw)

    assert note(0.0, 0.0) is None
    left = note(0.124, 0.0)
    assert left.startswith("image 'a.png':") and "12 %" in left and "left out" in left
    assert "kept" not in left
    both = note(0.39, 0.13)
    assert "39 %" in both and "26 % were left out" in both and "13 % kept" in both
    kept = note(0.9, 0.9, image="shot 3")
    assert kept.startswith("image 'shot 3':") and "90 %" in kept and "left out" not in kept
    assert "< 1 %" in note(0.003, 0.0)


def test_pose_notes_name_lit_bores_and_clipped_faces():
    from types import SimpleNamespace

    def notes(ratio, rim_first=False, clipped=0.0, held=False):
        return flange_pose.pose_notes(SimpleNamespace(
            image="a.png", clipped_edge_fraction=clipped, clipped_kept_fraction=0.0,
            hole_interior_ratio=ratio, holes_found_rim_first=rim_first,
            edge_offset_held=held), image="shot 2")

    assert notes(0.5) == [] and notes(float("nan")) == []
    assert notes(flange_pose.LIT_BORES_NOTE_RATIO - 0.01) == []
    lit = notes(0.93)
    assert len(lit) == 1 and lit[0].startswith("image 'shot 2':") and "0.93" in lit[0]
    assert "beyond the stated 1σ" in lit[0] and "from the rim" not in lit[0]
    assert "from the rim" in notes(0.93, rim_first=True)[0]
    held = notes(0.93, held=True)
    assert len(held) == 1 and "rests on the rim alone" in held[0]
    assert "beyond the stated 1σ" not in held[0]
    both = notes(1.1, clipped=0.2)
    assert len(both) == 2 and "clipped" in both[0] and "1.10" in both[1]
