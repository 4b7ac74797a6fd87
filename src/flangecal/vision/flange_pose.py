"""The flange pose of one image: detection → sub-pixel edges → paper pose → refined ML pose.

Pipeline of :func:`estimate_flange_pose`:

1. :func:`flangecal.vision.detect.detect_flange` finds the rim and names the holes.
2. Sub-pixel edges along the normals of each coarse ellipse, undistorted, give the contours'
   conics (``fit_conic`` + robust ``refine_conic``) and the paper method's pose
   (:func:`flangecal.vision.paper_method.paper_flange_pose`).  ``method="paper"`` stops here.
   When the detector found the holes only rim first (:mod:`flangecal.vision.rim_first`: their
   ellipses placed from a pose of the rim, not found as blobs), there is no paper pose: the
   paper method refuses the image, and the refined fits start from both circle-pose branches
   of the rim at their best spins (``Detection.rim_first_starts``), a near tie between them
   refused at the stricter ``BRANCH_AMBIGUOUS_RATIO_RIM_FIRST``.
   For a thick flange near a frontal view the first pass is checked against the hole
   pattern's own pose and repeated from it when that fits better (:func:`_check_hole_pattern`:
   a side wall brighter than the face can pull the rim's start several degrees off).
3. ``method="refined"``: each model circle is projected from the paper pose (dense samples,
   normals from the projected tangent, pointing from the bright to the dark side); edges are
   searched along those normals, with the curvature bias of the gradient maximum removed, and
   the pose + common edge offset are fitted to all of them
   (:func:`flangecal.vision.refine.refine_flange_pose`).  The edges are then searched again in a
   tighter window around the refined contours and the fit repeated.
4. Self-check of the holes, the only contours that fix the spin and tell the circle-pose
   branches apart: window-free correlations of their predicted contours with the image's edges
   over spin (:func:`_spin_scan`) and per-hole shifts (:func:`_hole_shifts`); a pose they
   disagree with is fitted again from the spin they give or from the other branch, and refused
   (``DetectionError``) when that does not agree either — after a second opinion: the
   rim-first detection (:func:`~flangecal.vision.detect.detect_rim_first`), whose pose must
   pass the same checks.  Where the bores are lit (``LIT_BORES_NOTE_RATIO``) the holes must
   agree to ``HOLE_MISPLACED_LIT_PX`` (:func:`_check_lit_holes`).
5. Lit bores: where the holes' interiors are nearly as bright as the face
   (:data:`LIT_HOLES_RATIO`), the final fit is repeated with an edge offset of the holes' own
   (:func:`_refit_lit_holes`), so that their weak, outward-biased mouths no longer set the
   distance, and with the common edge offset held at the value the rim's measured blur
   predicts (:func:`predicted_edge_offset_px`) where the image noise shows a gamma-encoded
   camera, at 0 where it shows a linear one (:func:`_camera_response`), so that the holes'
   pattern does not set it either.  Below that, from :data:`LIT_TIPS_RATIO`, a plate's holes'
   tips (their inner wall seen edge-on, its shading moving the edge outward) get an edge
   offset of their own in the tight pass where the image shows one.

Walls.  For a flange of ``thickness`` > 0 the cylindrical side wall shows beside part of the
rim, and its outer silhouette is a second edge near the rim; likewise each hole's inner wall
shows as a crescent inside the hole (its depth is not in the model: at least one diameter is
assumed).  From the current pose, each sample's wall band (the projected wall generator's
extent along the normal) is predicted; the search window stays inside half the band, samples
whose band is too narrow to separate the two edges at the image blur are dropped, and beside
the side wall the polarity is left free (the wall may be brighter or darker than the face).
In the tight pass the wall's far edge, the back rim (z = −thickness) where it forms the
silhouette in a band of ≥ ``WALL_CONTOUR_MIN_BAND_PX``, is observed as a contour of its own
(``WALL_CONTOUR``); it is dropped again when it disagrees with the rest
(:func:`_check_wall_contour`).

Edge offset.  Blur followed by a gamma curve shifts every edge towards its dark side, by an
amount that grows with the edge's contrast.  Each point's share of the fitted offset
(``ContourEdges.offset_weight``) is the shift of a blurred step after a gamma-1/2.2 curve with
the intensities measured on both sides of that edge (:func:`gamma_edge_shift`), normalised to a
median of 1; the scalar offset itself is fitted with the pose (≈ 0 for a linear camera).
The same model predicts the offset from the rim's measured edge width alone
(:func:`predicted_edge_offset_px`: the blur from the width, :func:`_blur_from_width`, times
the shape's scale), which the lit-bores refit uses; on sim.render it is within 0.01 px of
the fitted offset, on ray-traced views 0.064 px RMS (thin plates).

Convention
----------
``flange2cam`` maps flange-frame points (mm; z out of the face, x towards the pin) into the
OpenCV camera frame; ``cov6`` is the camera-frame left-perturbation covariance
``[rotvec (rad), translation (mm)]`` (``flange2cam_true = exp_pose(δ) @ flange2cam``); reported
standard deviations are 1σ in degrees and mm from that linearised covariance.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..camera import CameraModel
from ..errors import DegenerateError, DetectionError, InputError
from ..flange import FlangeModel
from ..geometry.conics import fit_conic, fit_conics_trimmed, refine_conic
from ..geometry.transforms import (angle_between_deg, translation_cov_from_pose_cov,
                                   transform_points)
from .detect import (BORDER_MARGIN_PX, Detection, _detect_gray, detect_rim_first,
                     edge_strength_sigmas, to_gray)
from .edges import EdgeField, directional_derivative, ellipse_samples, subpixel_edges
from .observation import FlangeObservation, PreparedEdges, edge_residuals, make_contour_edges
from .paper_method import PaperPose, paper_flange_pose
from .refine import MIN_TIP_POINTS, FitAbandoned, RefinedPose, refine_flange_pose
from .rim_first import hole_rims_px

logger = logging.getLogger(__name__)

METHODS = ("paper", "refined")

#: Arc-length spacing of the edge samples along every contour (px).
SAMPLE_SPACING_PX = 1.0
#: Search half-width around the coarse ellipses (detection accuracy) and around the paper pose.
COARSE_WINDOW_PX = 3.0
PAPER_WINDOW_PX = 2.5
#: Second pass: half-width = max(TIGHT_MIN_PX, TIGHT_SIGMAS · σ) around the refined contour.
TIGHT_MIN_PX = 1.0
TIGHT_SIGMAS = 5.0
#: Sample spacing (px) of the first pass around the paper pose: it only has to bring the pose
#: within the tight pass's window and pick the branch, so every second sample is enough (the
#: tight pass, which gives the result and its covariance, uses all of them).
FIRST_PASS_SPACING_PX = 2.0
#: Cauchy warm-up fits and rejection rounds (at most) of the first pass.
FIRST_PASS_WARMUP = 1
FIRST_PASS_ROUNDS = 1
#: Convergence (standard deviations of the estimate) of the rejection rounds of the fits
#: started from an already refined pose (the tight pass, the refit without the wall contour):
#: the rounds only select the inliers, which a 0.1 σ pose difference changes only at the rare
#: point right at the threshold; the final least-squares fit still converges to 10⁻³ σ.  The
#: first pass keeps the tighter FIRST_PASS_ROUND_TOL_SIGMA: its one round's inliers and σ
#: are also the branch score (_fit_score).
WARM_ROUND_TOL_SIGMA = 0.1
FIRST_PASS_ROUND_TOL_SIGMA = 1e-2
#: Smallest side-wall band (px) in which the rim and the wall's silhouette can still be told
#: apart at the image blur.
MIN_WALL_BAND_PX = 2.5
#: Name of the contour of the side wall's back rim (z = −thickness) where it forms the
#: flange's silhouette beside the face.
WALL_CONTOUR = "outer_wall"
#: Smallest band (px) beside the rim in which the back rim is observed as a contour of its own
#: (its edge separated from the rim at the blur, its wall-side level read inside the band).
WALL_CONTOUR_MIN_BAND_PX = 8.0
#: Fewest back-rim samples (per px of spacing) for the wall contour to be searched at all.
WALL_CONTOUR_MIN_SAMPLES = 40
#: The wall contour is dropped (and the pose fitted again without it) when fewer than this
#: share of its points are inliers, or when the mean of its inlier residuals exceeds
#: WALL_CONSISTENCY_SIGMAS standard errors (serial correlation included) plus
#: WALL_CONSISTENCY_FLOOR_PX: a chamfer, a wall that is not a cylinder of the flange's radius and
#: thickness, or a wall merging into the wrist must not bias the pose.
WALL_MIN_INLIER_SHARE = 0.5
WALL_CONSISTENCY_SIGMAS = 4.0
WALL_CONSISTENCY_FLOOR_PX = 0.05
#: Below this angle (deg) between the two circle-pose solutions' normals (a view within about
#: half of it of the face normal) the paper's pin-distance test is weak: both are refined.
CLOSE_BRANCHES_DEG = 25.0
#: Both branches are refined too, at any angle, when the paper's all-holes test is weak (the
#: two branches' hole RMS within this ratio of each other), i.e. the pin's |OO1| alone decides:
#: lit hole walls bias the hole conics and the pin's centre, and on ray-traced views the
#: paper's choice was the branch 29–42° off at ratios of 1.07–1.7 (stated σ 0.06–0.2°),
#: which the refined fits' common-points score rejects clearly (e.g. 2.28 against 1.27).  On
#: sim.render thick views the ratio is below 2.5 on 3 in 20, two of them < 25° apart anyway:
#: the second fit (~10 ms) is rarely spent.
WEAK_HOLES_RATIO = 2.5
#: When both branches are refined, the first pass (2 px spacing, no back-rim contour) decides
#: only if one branch's score is at least this factor worse; closer calls (rendered views seen
#: at 0.93–1.4) get the tight pass on both and the cross-evaluation of :func:`_cross_score`.
BRANCH_CLEAR_RATIO = 1.5
#: The second branch's first pass stops after its warm-up when the warm-up's score already
#: guarantees the clear call for the first branch: score > max(BRANCH_CLEAR_RATIO, 1) × the
#: first branch's score / WARMUP_SCORE_FLOOR, the lowest ratio of a first pass's final score to
#: its warm-up's allowed for (measured ≥ 0.87 over 208 thick-flange first passes, 1st
#: percentile 0.95): the same decision, without the rejection round and final fit of a branch
#: that loses.
WARMUP_SCORE_FLOOR = 0.8
#: Two first-pass fits whose normals are closer than this (deg) reached the same solution.
SAME_SOLUTION_DEG = 1.0
#: In a close call between the branches of a thick flange, a branch whose holes-only fit
#: (:func:`_check_hole_pattern`) scores this factor worse than the other's loses, whatever the
#: rim says (rendered views: 0.07–0.18 px at the right branch, 0.97–1.30 px at the wrong one).
HOLE_BRANCH_RATIO = 4.0
#: Residuals beyond this many σ count as a constant in :func:`_cross_score` (truncated loss).
CROSS_SCORE_CLIP_SIGMAS = 3.0
#: Near-frontal views of a thick flange (both branches fitted): the hole pattern's own pose is
#: fitted and, when its normal is more than HOLE_CHECK_SIGMAS of its σ from the first pass's,
#: the first pass is repeated from it (:func:`_check_hole_pattern`).  HOLE_NOISE_CORRELATION
#: is the square root of the edge noise's serial-correlation factor (3–4 on rendered images),
#: which the first pass's covariance leaves out.
HOLE_CHECK_SIGMAS = 1.0
HOLE_NOISE_CORRELATION = 2.0
#: Gaussian-derivative scale of the edge filter (px).
EDGE_FILTER_SIGMA_PX = 1.0
#: Gaussian-derivative scale (px) of the pose fit's edge searches, and of those beside a wall
#: (a side wall or a hole's inner wall that shows).  In white noise the scatter of a gradient
#: maximum is 3σ_t⁶/(8σ_f⁵σ_b) times the Cramér–Rao bound of the edge position (σ_f the
#: filter, σ_b the blur before it, σ_t² = σ_b² + σ_f²): 4.0 at σ_f = 1 px and 2.4 at 1.3 px
#: for a 1.1 px blur.  Beside a wall the wider filter reaches the wall's second edge (measured:
#: 3× the normal error on near-frontal thick views), so those samples keep the narrow one.
FINE_FILTER_SIGMA_PX = 1.3
WALL_FILTER_SIGMA_PX = 1.0
#: A side-walled flange's rim keeps the narrow filter all round when the face is tilted more
#: than this (deg) from the viewing ray: on thick renders in front of a wrist body the wider
#: filter made views tilted 30–60° worse (normal RMS 0.044 → 0.050°; not without the wrist,
#: mechanism not found), while below 30° it helps (12–30°: 0.085 → 0.068°).
RIM_FINE_MAX_TILT_DEG = 30.0
#: Margin (px) of the fine-scale gradient field beyond the first searches that use it.
FIELD_GROW_PX = 6.0
#: Smallest blur before the edge filter (px) that the edge-offset shape model assumes.
MIN_PRE_FILTER_BLUR_PX = 0.5
#: Nominal encoding gamma of the edge-offset shape model (sRGB-like; the fitted offset scales
#: the shape, and goes to 0 for a linear camera).
NOMINAL_GAMMA = 1 / 2.2
#: Distance (px) from an edge at which its bright and dark levels are read (and 1, 2 px further).
LEVEL_PROBE_PX = 3.0
#: Moving-average length (samples along the contour) of the edge-shift shape.
LEVEL_SMOOTH_SAMPLES = 9
#: Clipped (saturated) face.  Within the flange's bounding box, at least SATURATED_MIN_PIXELS
#: pixels at full scale (255 on the 0–255 grey scale of ``to_gray``: the top code of 8-bit
#: data, 2^k − 1 of uint16 data, white in all three colour channels) mark the face as clipped
#: (a noisy unclipped face has a few pixels at its maximum; a noise-free or quantised flat one
#: many, but below full scale).  A sensor clipping below its container's top code (a 14-bit
#: white level, video range, one colour channel alone) is not recognised.  An edge sample
#: whose bright-side level probes (median of the three) read within SATURATED_MARGIN grey
#: levels of it is left out (docs/pose.md, step 6: the median of the probes measured best):
#: the clip cuts off the top of its profile, which moves the gradient maximum towards the dark
#: side by an amount the levels cannot tell (the true bright level is unknown).  A contour
#: that would keep less than SATURATED_KEEP_FRACTION of its samples keeps them all: clipped
#: nearly all round, its shift is nearly uniform, which the fitted offset takes up in part
#: (FlangePose.clipped_kept_fraction).
SATURATED_MIN_PIXELS = 50
SATURATED_GREY = 255.0 - 1e-3
SATURATED_MARGIN = 2.0
SATURATED_KEEP_FRACTION = 0.25

#: Spin re-search (:func:`_spin_scan`): the holes' predicted contours are correlated with the
#: image's edges over ±SPIN_SCAN_DEG about the face normal (the rim does not move), in steps
#: that move the holes by SPIN_SCAN_STEP_PX, with SPIN_SCAN_SAMPLES samples per hole.  The range
#: stays well inside the 45° between neighbouring holes (no alias; for other hole patterns it is
#: cut to 0.45 × the smallest angular gap between holes) and beyond the holes' own
#: angular radius seen from the centre (8.6° for the paper flange), so that a start whose holes
#: miss the real ones entirely is still inside it.
SPIN_SCAN_DEG = 10.0
SPIN_SCAN_STEP_PX = 1.0
SPIN_SCAN_SAMPLES = 16
#: A correlation peak that moves the holes by more than this (px) from the first pass's fit
#: restarts the fit there; after the tight pass the same disagreement fails the image.  The
#: first pass is within ~0.1 px of the truth on ordinary images, the tight pass's window is
#: ≥ TIGHT_MIN_PX: a hole displaced by more has edges outside its search.
SPIN_RESTART_PX = 1.0
#: Per-hole check (:func:`_hole_shifts`): each hole's contour is correlated with the edges over
#: image shifts within ±HOLE_SHIFT_REACH_PX (step HOLE_SHIFT_STEP_PX, parabola-refined); a hole
#: whose best shift is at the reach, or more than HOLE_MISPLACED_PX from the holes' common shift,
#: is misplaced (measured on ordinary and 2×-noise thick renders: ≤ 0.25 px; a wrong pose:
#: 2–9 px).  At least HOLE_MISPLACED_MIN of them fail
#: the pose (one hole alone may be disturbed locally: the robust fit copes with that).
HOLE_SHIFT_REACH_PX = 3.0
HOLE_SHIFT_STEP_PX = 1.0
HOLE_MISPLACED_PX = 1.5
HOLE_MISPLACED_MIN = 2
#: When holes at HOLE_SHIFT_REACH_PX agree with the others' common shift, the check looks again
#: within this reach and applies the same rules there.
HOLE_SHIFT_WIDE_REACH_PX = 6.0
#: Lit bores (:func:`_hole_interior_ratio`): when the holes' interiors are at least this
#: fraction of the face's grey level, the final fit is repeated with an edge offset of the
#: holes' own (:func:`_refit_lit_holes`).  A bore lit to near the face's level leaves a weak
#: step at the mouth, and a thin dark feature there (the wall seen edge-on, a shadow line)
#: moves that weak edge outwards by much of its width: on ray-traced views the median range
#: error grows from 0.02–0.07 mm at ratios < 0.4 to 0.3–0.5 mm at 0.75–0.9 and ≈ 1 mm above.
#: Darker bores keep the common offset, which their sizes fix far more precisely than the
#: rim's perspective alone (sim.render's, a dark bottom and a wall at 0.28, reach 0.66; fitted
#: with the holes' own offset there, the centre p95 grows from 0.18 to 0.26 mm).  Freed of
#: the holes' sizes, the common offset is set by the holes' pattern against the rim, which the
#: lit walls bias as well; the refit holds it at the blur's prediction for a gamma-encoded
#: camera and at 0 for a linear one, where the image noise tells which
#: (``PREDICTED_OFFSET_STD_PX``, :func:`_camera_response`): on 720 ray-traced views (seeds
#: 1–3) the range error of thin plates at ratios ≥ 0.9 went from a median of −1.26 mm (p95
#: 5.9 mm, 10× its stated σ) to −0.025 mm (p95 1.0 mm; 0.43 mm at a stated σ of 0.30 mm
#: where held, 16 of 18), the normal's p95 from 0.32 to 0.07° (0.04° where held); at
#: 0.75–0.9 the range p95 from 1.4 to 0.46 mm; on 8 mm flanges (held in 43 of 79) the range
#: p95 from 1.2–1.5 to 0.8–1.4 mm, the normals unchanged; on 720 linear views the thin lit
#: plates' range p95 from 3.8 to 0.12 mm (docs/pose.md, step 10).
LIT_HOLES_RATIO = 0.75
#: On a plate (thickness 0) whose holes' interiors are lit to at least this share of the face
#: and below LIT_HOLES_RATIO (where their sizes still set the distance), judged at the tight
#: pass's start, each hole's samples whose outward image normal lies within acos(LIT_TIP_COS)
#: = 45° of the perpendicular to the face's tilt there — its "tips", where the inner wall is
#: seen edge-on — get an edge offset of their own (``refine_flange_pose(...,
#: tip_edge_offset=True)``), kept where it differs from 0 by more than TIP_OFFSET_SIGMAS of
#: its σ and explaining at least TIP_MIN_INLIER_SHARE of the tip samples (else the final
#: weighted fit is repeated with one offset for all edges: unbiased tips' sizes help fix the
#: distance).  A lit wall's shading rises inward from the mouth there
#: (under a light at the lens with the cosine between wall normal and view, 0 at the tip), so
#: the gradient maximum sits outside the mouth: at the true pose of a ray-traced plate (light
#: at the lens, gamma 1, no noise) by 0.12–0.24 px at the tips and < 0.04 px elsewhere.  With
#: one offset for all edges the holes looked larger and the flange nearer: on the 129
#: ring-lit thin views with ratios 0.4–0.75 (seeds 1–5) the range error was −0.14 / −0.23 mm
#: median (1280×960 / 1024×768, 3–4 stated σ), with the tips' offset −0.03 / −0.02 mm.  Below
#: 0.4 the walls are dark or shadowed.  On 8 mm flanges it took the ring-lit views' range bias
#: from −0.1 to +0.1 mm (another bias, of the rim beside the lit side wall, no longer offset)
#: and the ray-traced paper-layout calibration's ``cam2vflange`` from 0.144 to 0.165 mm:
#: plates only (docs/pose.md, step 11).
LIT_TIPS_RATIO = 0.4
LIT_TIP_COS = math.cos(math.radians(45.0))
TIP_OFFSET_SIGMAS = 3.0
#: ... and only where at least this share of the tip samples are inliers of that fit.
TIP_MIN_INLIER_SHARE = 0.5
#: 1σ (px) of the common edge offset that the rim's blur predicts
#: (:func:`predicted_edge_offset_px`), which the lit-holes refit holds, for a plate and for a
#: flange whose side wall shows beside the rim (the wall's own edge next to it makes the rim's
#: width measurement noisier): on 720 ray-traced views with dark bores (ratio < 0.4, where the
#: fitted offset is right: range errors 0.01 mm median) the fitted offset differs from the
#: prediction by 0.064 px RMS on plates (mean −0.036, p5–p95 −0.12…+0.04) and by 0.084 px on
#: 8 mm flanges (mean −0.045, p5–p95 −0.15…+0.06).
PREDICTED_OFFSET_STD_PX = 0.065
PREDICTED_OFFSET_STD_WALL_PX = 0.085
#: The response check of the held offset (:func:`_camera_response`).  The ratio of the face's
#: pixel noise to the background's below which the camera is taken for gamma-encoded (a linear
#: one cannot go below 1 on a face brighter than its background); the steepest gamma curve
#: accepted (1/1.8) and the margin above what it could give at the measured levels from which
#: the camera is taken for linear; the levels (grey, 0–255) at or beyond which the noise
#: cannot be read (a face clipped at white: 0.56 on linear views; a background clipped at
#: black), the least face/background contrast, and the largest whiteness (the residual's
#: variance against the pixels 2 px away over that against the neighbours: 1 for white noise).  Measured with faces unclipped: ray-traced
#: gamma cameras 0.26–0.97, linear ones 1.09–2.6; sim.render's realistic scenes 0.72–0.80 and
#: 1.42–1.56, turning marks or not.  A linear camera's offset is held at 0: on its
#: ray-traced views with dark bores the fitted offset is −0.028 ± 0.038 px (RMS 0.048).
GAMMA_NOISE_RATIO_MAX = 0.95
RESPONSE_GAMMA_MAX = 1 / 1.8
LINEAR_NOISE_MARGIN = 0.05
RESPONSE_MAX_LEVEL = 245.0
RESPONSE_MIN_LEVEL = 8.0
RESPONSE_MIN_CONTRAST = 1.3
NOISE_WHITENESS_MAX = 1.15
#: Margin (px) of the noise samples from the rim and the holes, and the fewest pixels per
#: region (:func:`_region_noise`).
NOISE_MARGIN_PX = 5.0
NOISE_MIN_PIXELS = 200
#: Spacing (px) of the face's noise samples, and the most samples per region (a few thousand
#: measure σ to ~2 %).
NOISE_SPACING_PX = 2.0
NOISE_MAX_SAMPLES = 20000
#: From this ratio on (the bores lit nearly to the face's level) the pose carries a note
#: (:func:`pose_notes`): the holes' mouths are then weak edges beside thin dark lines, so the
#: distance rests on the rim's blur (its stated σ is several times that of a view with dark
#: bores: 0.32 against 0.035 mm on thin plates) or, where the offset could not be held (the
#: noise does not tell the camera's response), is biased by the lit walls beyond its stated σ
#: (ray-traced thin plates before the held offset: −1.3 mm median, 10× the stated σ).
LIT_BORES_NOTE_RATIO = 0.9
#: Where the bores are lit that far (``LIT_BORES_NOTE_RATIO``), at least ``HOLE_MISPLACED_MIN``
#: holes off their common shift by more than this (:func:`_misplaced_holes`, at the final
#: pose) refuse the pose instead of ``HOLE_MISPLACED_PX``: such mouths are weak edges of
#: either polarity beside thin shadow lines, and the spin they settle on can be a degree off
#: while each hole stays within 1.5 px.  Of 701 ray-traced views answered within 1.5 px (seeds
#: 1–3), the 7 with bores lit to ≥ 0.9 whose second-worst hole lay > 0.75 px off were all wrong
#: (stated σ of the spin 0.02–0.11°): six spins 0.9–1.25° off, the seventh the centre 2.4 mm;
#: three centres 1.5–2.8 mm off.  With darker bores holes lie up to 1.2 px off at right poses
#: (crescents of lit walls), spins ≤ 0.005° off.
HOLE_MISPLACED_LIT_PX = 0.75
#: A close call whose whole-contour scores are within ``BRANCH_CLEAR_RATIO`` while the
#: holes-only fit of the winner scores more than this times the loser's is refused: the
#: evidence conflicts.  On a ray-traced 7°-tilted thin view under a light at the lens (bores
#: lit to 0.94) the branch 13.5° off won on the contours (stated σ 0.08°) while the holes alone
#: scored 0.25 against the right branch's 0.10 px; the one right view of 1200 ray-traced
#: views with holes this much against its winner had the contours' call clear (2.15).
HOLE_CONFLICT_RATIO = 2.0
#: Close calls between the two circle-pose branches (both tight passes judged on the same
#: points, :func:`_cross_score`) closer than this ratio of scores, with normals more than 3
#: stated σ apart, are refused rather than guessed unless the holes reject the loser
#: (:func:`_check_tie`): on near-frontal ray-traced thin views with lit hole walls the wrong
#: branch (11–13° off, stated σ 0.05–0.09°) won by 1–2 % and the right one by as little as
#: 0.6 %, with the holes agreeing with both; on sim.render's near-frontal views the right
#: branch wins by ≥ 1.26×, and at steep views a tie is settled by the holes (a 54° hard view:
#: 0.9 %, the loser's holes 2–9 px off).
BRANCH_AMBIGUOUS_RATIO = 1.05
#: The same for a detection whose holes the rim-first search placed (no hole blob was found,
#: :mod:`flangecal.vision.rim_first`): its holes are faint or lit, so their edges separate
#: the branches less.  Measured with every ray-traced view of seed 1 detected that way (240
#: views): right near-frontal branches won by ≥ 1.30, a wrong one (17° off) by 1.09.
BRANCH_AMBIGUOUS_RATIO_RIM_FIRST = 1.2
#: Least median edge strength of the fitted rim, in units of the pixel noise's 1σ after the
#: edge filter (``_rim_contrast_sigmas``): below it the rim is not seen against what lies
#: behind it (a wrist or wall as bright as the face) and the pose rests on noise.  Measured: the
#: rims of sim.render and ray-traced images (thick and thin, both sizes, randomised light and
#: levels) ≥ 20; two sim.render views with the wrist as bright as the face, whose holes the
#: detector found but whose rims it followed into noise, 1–3 (normal errors 14–15° at a stated
#: σ of 1.3°).
RIM_MIN_CONTRAST_SIGMAS = 6.0

@dataclass(frozen=True)
class FlangePose:
    """Pose of the flange in one image, with its uncertainty.

    Attributes
    ----------
    image : str
        Image name.
    flange2cam : ndarray, shape (4, 4)
        Flange pose in the camera frame, mm.
    cov6 : ndarray, shape (6, 6)
        Left-perturbation covariance ``[rotvec (rad), translation (mm)]`` of ``flange2cam``,
        camera frame; NaN for ``method="paper"`` (the paper method has no covariance model).
    normal_cam : ndarray, shape (3,)
        Face normal (flange +z, out of the face, towards the camera) in the camera frame.
    center_cam_mm : ndarray, shape (3,)
        Flange-frame origin (centre of the face) in the camera frame, mm.
    std : dict
        1σ ``{"normal_deg", "center_mm", "spin_deg"}``: tilt of the normal (rotation about the
        in-plane axes), RMS of the centre's position error, rotation about the normal.
    rms_px : float
        RMS edge residual (px) of the points used.
    alternative : ndarray, shape (4, 4)
        The paper method's rejected solution (the other circle-pose branch).
    method : str
        ``"paper"`` or ``"refined"``.
    missing_holes : tuple of str
        Holes the detector did not find (their edges are not used).
    observation : FlangeObservation
        Edge points used (with inlier masks).
    edge_offset_px : float
        Fitted common edge shift towards the dark side (px); 0 for the paper method.
    hole_edge_offset_px : float or None
        The holes' own further shift (px) where their bores were lit and fitted with an offset
        of their own (``LIT_HOLES_RATIO``); None otherwise.
    tip_edge_offset_px : float or None
        The holes' tips' own further shift (px) where a plate's bores were lit and the tips'
        own offset was fitted and significant (``LIT_TIPS_RATIO``, ``TIP_OFFSET_SIGMAS``);
        None otherwise.
    sigma_px : float
        Edge noise 1σ (px) from the fit; NaN for the paper method.
    paper : PaperPose or None
        The paper stage's full result.
    clipped_edge_fraction : float
        Share of the final fit's edge samples whose bright side was clipped (a saturated face,
        ``SATURATED_MIN_PIXELS``), left out or kept; 0 when none was (the paper method does not
        measure it: 0, and null in the pose JSON).
    clipped_kept_fraction : float
        The share of them that was kept (their contours were clipped nearly all round), so
        that the pose carries their unknown bias; 0 when none was.
    hole_interior_ratio : float
        Median grey level inside the holes over that of the face around them, at the final
        pose (:func:`_hole_interior_ratio`); NaN when not measured (the paper method).  From
        ``LIT_BORES_NOTE_RATIO`` on, :func:`pose_notes` says what lit bores do to the pose.
    holes_found_rim_first : bool
        The holes were placed rim first (:mod:`flangecal.vision.rim_first`): because no hole
        showed as a blob, or as the second opinion (``rim_first_second_opinion``).
    rim_first_second_opinion : bool
        The blobs were found, but the holes' edges refused every pose fitted from them, and
        the rim-first detection's pose passed the checks instead (:func:`estimate_flange_pose`).
    edge_offset_held : bool
        The bores were lit (``LIT_HOLES_RATIO``) and the common edge offset was held instead
        of fitted: at the value the rim's blur predicts (:func:`predicted_edge_offset_px`) for
        a gamma-encoded camera, at 0 for a linear one (:func:`_camera_response`);
        ``edge_offset_px`` is then that value, and the covariance includes its uncertainty.
    """

    image: str
    flange2cam: np.ndarray
    cov6: np.ndarray
    normal_cam: np.ndarray
    center_cam_mm: np.ndarray
    std: dict
    rms_px: float
    alternative: np.ndarray
    method: str
    missing_holes: tuple
    observation: FlangeObservation
    edge_offset_px: float = 0.0
    sigma_px: float = float("nan")
    paper: PaperPose | None = field(default=None, repr=False)
    hole_edge_offset_px: float | None = None
    tip_edge_offset_px: float | None = None
    clipped_edge_fraction: float = 0.0
    clipped_kept_fraction: float = 0.0
    hole_interior_ratio: float = math.nan
    holes_found_rim_first: bool = False
    rim_first_second_opinion: bool = False
    edge_offset_held: bool = False


def pose_std_deg_mm(flange2cam, cov6) -> dict:
    """1σ of the normal (deg), the centre (mm, RMS of the 3-D error) and the spin (deg).

    Parameters
    ----------
    flange2cam : ndarray, shape (4, 4)
    cov6 : ndarray, shape (6, 6)
        Camera-frame left-perturbation covariance ``[rotvec (rad), translation (mm)]``.

    Returns
    -------
    dict
        ``{"normal_deg", "center_mm", "spin_deg"}``; NaN when ``cov6`` is not finite.

    Convention
    ----------
    A left rotation ``w`` tilts the normal ``n`` by ``w × n`` (the components of ``w``
    perpendicular to ``n``) and spins the flange by ``w · n``.
    """
    cov6 = np.asarray(cov6, dtype=np.float64)
    if not np.all(np.isfinite(cov6)):
        return {"normal_deg": float("nan"), "center_mm": float("nan"), "spin_deg": float("nan")}
    T = np.asarray(flange2cam, dtype=np.float64)
    n = T[:3, 2]
    cov_w = cov6[:3, :3]
    P = np.eye(3) - np.outer(n, n)
    normal = np.sqrt(max(np.trace(P @ cov_w @ P), 0.0))
    spin = np.sqrt(max(float(n @ cov_w @ n), 0.0))
    cov_t = translation_cov_from_pose_cov(T, cov6)
    return {"normal_deg": float(np.degrees(normal)),
            "center_mm": float(np.sqrt(max(np.trace(cov_t), 0.0))),
            "spin_deg": float(np.degrees(spin))}


# --------------------------------------------------------------------------------------------
# sampling the predicted contours
def _circle_samples(camera: CameraModel, flange2cam, center_xy, radius: float, z: float = 0.0,
                    spacing_px: float = SAMPLE_SPACING_PX):
    """Projected circle samples: angles (M,), points (M, 2) px, outward unit normals (M, 2),
    signed curvature (M,) 1/px for the outward normals (negative: centre inward)."""
    theta, p0, normal, kappa, _, _ = _circles_samples(camera, flange2cam,
                                                      [(center_xy, radius, z, ())], spacing_px)[0]
    return theta, p0, normal, kappa


def _circles_samples(camera: CameraModel, flange2cam, circles, spacing_px: float):
    """:func:`_circle_samples` of several circles from two projection calls in all.

    ``circles``: ``(center_xy, radius, z, extra_z)`` per circle, ``extra_z`` a sequence of
    flange-frame heights at which the same angles are projected as well (e.g. a wall's other
    rim).  Returns per circle ``(theta, points, outward normals, signed curvature, [points at
    each extra z], normalised coordinates of the points)``; every point is projected exactly as
    one circle at a time would be (the per-call overhead of the lens model is the cost here,
    not the points).
    """
    T = np.asarray(flange2cam, dtype=np.float64)
    k = len(circles)
    cx = np.array([float(c[0][0]) for c in circles])
    cy = np.array([float(c[0][1]) for c in circles])
    radius = np.array([float(c[1]) for c in circles])
    z = np.array([float(c[2]) for c in circles])
    # perimeter probes and centres of all circles in one call (48 probes + the centre each)
    probe_theta = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    probe_P = np.empty((k, 49, 3))
    probe_P[:, :48, 0] = cx[:, None] + radius[:, None] * np.cos(probe_theta)
    probe_P[:, :48, 1] = cy[:, None] + radius[:, None] * np.sin(probe_theta)
    probe_P[:, 48, 0], probe_P[:, 48, 1] = cx, cy
    probe_P[:, :, 2] = z[:, None]
    probes = camera.project(transform_points(T, probe_P.reshape(-1, 3))).reshape(k, 49, 2)
    ring = np.concatenate([probes[:, :48], probes[:, :1]], axis=1)
    perimeters = np.sum(np.sqrt(np.sum(np.diff(ring, axis=1) ** 2, axis=2)), axis=1)
    h = 1e-4
    # the samples, both finite-difference neighbours and the extra heights: one call
    thetas, angles, heights, owners = [], [], [], []
    for i, (_, _, _, extra_z) in enumerate(circles):
        n = max(48, int(np.ceil(float(perimeters[i]) / spacing_px)))
        theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
        thetas.append(theta)
        angles += [theta, theta + h, theta - h] + [theta] * len(extra_z)
        heights += [np.full(3 * n, z[i])] + [np.full(n, ze) for ze in extra_z]
        owners.append(np.full((3 + len(extra_z)) * n, i))
    angle = np.concatenate(angles)
    owner = np.concatenate(owners)
    blocks = [np.column_stack([cx[owner] + radius[owner] * np.cos(angle),
                               cy[owner] + radius[owner] * np.sin(angle),
                               np.concatenate(heights)])]
    probes = probes.reshape(-1, 2)
    # camera.project written out, keeping the normalised coordinates (the start of the edge
    # points' undistortion, see _observation)
    cam_pts = transform_points(T, np.vstack(blocks))
    with np.errstate(divide="ignore", invalid="ignore"):
        normalised = cam_pts[:, :2] / cam_pts[:, 2][:, None]
    normalised[cam_pts[:, 2] <= 0] = np.nan
    projected = camera.distort(normalised)
    # rows of the samples and of their ± h neighbours of all circles, in circle order
    counts = [len(theta) for theta in thetas]
    offsets = np.cumsum([0] + [(3 + len(c[3])) * n for c, n in zip(circles, counts)])
    rows0 = np.concatenate([o + np.arange(n) for o, n in zip(offsets, counts)])
    p0, pp, pm = projected[rows0], projected[rows0 + np.repeat(counts, counts)], \
        projected[rows0 + 2 * np.repeat(counts, counts)]
    d1 = (pp - pm) / (2 * h)
    d2 = (pp - 2 * p0 + pm) / (h * h)
    speed = np.linalg.norm(d1, axis=1)
    tangent = d1 / speed[:, None]
    # rotate the tangent by −90°: with the circle's angle increasing, that is outward when the
    # image contour runs counter-clockwise in the y-down image, inward otherwise; fixed per
    # circle by a test
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    centres = np.repeat(probes[48::49], counts, axis=0)
    outward = np.sum((p0 - centres) * normal, axis=1)
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    # curvature magnitude; the centre of curvature of a convex contour is inward
    kappa = np.abs(cross) / speed ** 3
    out, at = [], 0
    for i, (_, _, _, extra_z) in enumerate(circles):
        n = counts[i]
        sl = slice(at, at + n)
        at += n
        extra = [projected[offsets[i] + (3 + j) * n:offsets[i] + (4 + j) * n]
                 for j in range(len(extra_z))]
        normal_i = normal[sl]
        if np.mean(outward[sl]) < 0:
            normal_i = -normal_i
        out.append((thetas[i], p0[sl], normal_i, -kappa[sl], extra, normalised[rows0[sl]]))
    return out


def _wall_bands(camera: CameraModel, flange2cam, center_xy, radius: float, depth: float, theta,
                points, normals_out) -> np.ndarray:
    """Signed image length (px) along the outward normal of the cylinder wall below each circle
    sample: the projection of the generator from z = 0 to z = −depth, minus the sample.

    For the outer rim a positive value is the side wall showing outside the face; for a hole a
    negative value is its inner wall showing inside the hole (a crescent).
    """
    T = np.asarray(flange2cam, dtype=np.float64)
    cx, cy = float(center_xy[0]), float(center_xy[1])
    back = np.column_stack([cx + radius * np.cos(theta), cy + radius * np.sin(theta),
                            np.full(theta.shape, -depth)])
    back_px = camera.project(transform_points(T, back))
    return _bands_from(back_px, points, normals_out)


def _bands_from(back_px, points, normals_out) -> np.ndarray:
    """:func:`_wall_bands` from the projected back rim ``back_px`` (M, 2)."""
    return np.sum((back_px - points) * normals_out, axis=1)


@dataclass(frozen=True)
class _Search:
    name: str
    center_xy: np.ndarray
    radius: float
    bright_inside: bool
    points: np.ndarray      # (M, 2) predicted px
    normals: np.ndarray     # (M, 2) bright → dark
    curvature: np.ndarray   # (M,) signed for ``normals``
    lo: np.ndarray          # (M,)
    hi: np.ndarray          # (M,)
    polarity: np.ndarray    # (M,) +1 or 0
    filter_sigma: np.ndarray  # (M,) edge filter scale (px)
    plane_z: float = 0.0    # flange-frame z of the circle (−thickness: the wall's back rim)
    inner_probe: np.ndarray | None = None  # (M,) distance (px) of the bright-side level probe
    anchor_px: np.ndarray | None = None    # (M, 2) the projected model points (px) ...
    anchor_norm: np.ndarray | None = None  # (M, 2) ... and their normalised coordinates
    tip: np.ndarray | None = None          # (M,) bool: a hole's edge-on tips (lit bores)


def _predicted_searches(camera: CameraModel, flange: FlangeModel, flange2cam, names,
                        window_px: float, edge_offset_px: float = 0.0,
                        band_margin_px: float = 1.0,
                        spacing_px: float = SAMPLE_SPACING_PX,
                        wall_contour: bool = False, fine_filter: bool = False,
                        lit_bores: bool = False) -> list[_Search]:
    """Edge searches along the predicted contours of ``names`` for the pose ``flange2cam``
    (with ``wall_contour``, also along the side wall's back rim where it shows beside the
    face: :func:`_wall_contour_search`).  With ``fine_filter`` the samples beside no wall are
    searched at ``FINE_FILTER_SIGMA_PX`` and those beside one at ``WALL_FILTER_SIGMA_PX`` (the
    tight pass), else all at ``EDGE_FILTER_SIGMA_PX`` (the first pass only has to reach the
    tight window: one filter scale, one search call).  With ``lit_bores`` the holes' tips are
    flagged (``_Search.tip``, ``LIT_TIPS_RATIO``)."""
    # every projection of every contour in one batch (see _circles_samples): the wall depth
    # below each circle, and the back rim's own samples for the wall contour
    chosen = [(name, center, radius) for name, center, radius in flange.circles()
              if name in names]
    depths = [flange.thickness if name == "outer" else max(2.0 * radius, flange.thickness)
              for name, _, radius in chosen]
    batch = [(center, radius, 0.0, (-depth,) if depth > 0 else ())
             for (_, center, radius), depth in zip(chosen, depths)]
    with_wall = wall_contour and flange.thickness > 0 and any(n == "outer" for n, _, _ in chosen)
    if with_wall:
        outer_center, outer_radius = next((c, r) for n, c, r in chosen if n == "outer")
        batch.append((outer_center, outer_radius, -float(flange.thickness), (0.0,)))
    samples = _circles_samples(camera, flange2cam, batch, spacing_px)
    T = np.asarray(flange2cam, dtype=np.float64)
    centre = T[:3, 3]
    view_tilt = angle_between_deg(T[:3, 2], -centre)
    if lit_bores:
        tilt_dirs = _tilt_directions_px(camera, T, [c for _, c, _ in chosen])
    out = []
    for index, ((name, center, radius), depth, (theta, pts, n_out, k_out, extra, norm)) in \
            enumerate(zip(chosen, depths, samples)):
        bright_inside = name == "outer"
        normals = n_out if bright_inside else -n_out
        curvature = k_out if bright_inside else -k_out
        # the observed edge sits edge_offset_px towards the dark side: centre the window there
        anchor = pts
        pts = pts + edge_offset_px * normals
        m = len(pts)
        lo, hi = np.full(m, -window_px), np.full(m, window_px)
        polarity = np.ones(m)
        keep = np.ones(m, dtype=bool)
        wall_near = np.zeros(m, dtype=bool)
        # A cylinder wall beside the contour shows a second edge of its own: the flange's side
        # wall outside the rim (thickness > 0), a hole's inner wall inside it (its depth is not
        # in the model; at least the hole's diameter is assumed).  Three cases per sample, with
        # a margin for the pose's own error: the wall clearly hidden (a plain edge), a band
        # wide enough to keep the search inside its first half, or a band so narrow that the
        # two edges merge at the blur (dropped).  Beside the side wall the polarity is left free
        # (the wall may be brighter or darker than the face).
        if depth > 0:
            rim = pts - edge_offset_px * normals
            band = _bands_from(extra[0], rim, n_out)
            if not bright_inside:
                band = -band  # along the inward (bright → dark) normal
            hidden = band <= -band_margin_px
            wide = band >= MIN_WALL_BAND_PX + band_margin_px
            hi = np.where(wide, np.minimum(hi, 0.5 * band - band_margin_px), hi)
            if bright_inside:
                polarity = np.where(wide, 0.0, polarity)
            keep = hidden | wide
            # a wide filter would reach the wall's second edge: the narrow one beside a wall
            wall_near = ~hidden
        tip = (np.abs(n_out @ tilt_dirs[index]) < LIT_TIP_COS if lit_bores and not bright_inside
               else None)
        sel = keep & (hi > lo + 0.5)
        if fine_filter:
            narrow = wall_near | (bright_inside and depth > 0
                                  and view_tilt > RIM_FINE_MAX_TILT_DEG)
            scale = np.where(narrow, WALL_FILTER_SIGMA_PX, FINE_FILTER_SIGMA_PX)
        else:
            scale = np.full(m, EDGE_FILTER_SIGMA_PX)
        out.append(_Search(name, np.asarray(center, float), float(radius), bright_inside,
                           pts[sel], normals[sel], curvature[sel], lo[sel], hi[sel],
                           polarity[sel], anchor_px=anchor[sel], anchor_norm=norm[sel],
                           filter_sigma=scale[sel], tip=None if tip is None else tip[sel]))
        if bright_inside and with_wall:
            wall = _wall_contour_from(samples[-1], center, radius, -float(flange.thickness),
                                      window_px, band_margin_px, spacing_px)
            if wall is not None:
                out.append(wall)
    return out


def _tilt_directions_px(camera: CameraModel, flange2cam, centers) -> np.ndarray:
    """Unit image direction (K, 2) in which the face normal at each flange-frame point
    ``centers`` (K, 2) projects: the direction of the face's tilt there, along which a hole's
    inner wall shows (zero rows where the normal there points through the camera centre:
    every sample of such a hole counts as a tip, its wall seen edge-on all round)."""
    T = np.asarray(flange2cam, dtype=np.float64)
    xy = np.asarray(centers, dtype=np.float64).reshape(-1, 2)
    pts = np.column_stack([xy, np.zeros(len(xy))])
    ends = transform_points(T, np.vstack([pts, pts + [0.0, 0.0, 1.0]]))
    uv = camera.project(ends)
    d = uv[len(xy):] - uv[:len(xy)]
    length = np.linalg.norm(d, axis=1)
    return np.where(length[:, None] > 1e-9, d / np.maximum(length, 1e-12)[:, None], 0.0)


def _wall_contour_search(camera: CameraModel, flange: FlangeModel, flange2cam, center_xy,
                         radius: float, window_px: float, band_margin_px: float,
                         spacing_px: float) -> _Search | None:
    """Edge search along the back rim (z = −thickness) where the side wall shows beside the
    face in a band of at least ``WALL_CONTOUR_MIN_BAND_PX``, or None.

    There the back rim is the flange's silhouette (the convex hull of both rims), an edge from
    the wall to whatever lies behind: polarity free, nominal bright side the wall (inside), the
    search kept to the outer half of the band, the wall's level read inside the band.
    """
    z = -float(flange.thickness)
    sample = _circles_samples(camera, flange2cam, [(center_xy, radius, z, (0.0,))],
                              spacing_px)[0]
    return _wall_contour_from(sample, center_xy, radius, z, window_px, band_margin_px,
                              spacing_px)


def _wall_contour_from(sample, center_xy, radius: float, z: float, window_px: float,
                       band_margin_px: float, spacing_px: float) -> _Search | None:
    """:func:`_wall_contour_search` from the back rim's samples ``sample`` (an entry of
    :func:`_circles_samples` with the face, z = 0, as its extra height)."""
    theta, pts, n_out, k_out, (front,), norm = sample
    cx, cy = float(center_xy[0]), float(center_xy[1])
    # the band along the back rim's outward normal: from the face rim out to the back rim
    band = np.sum((pts - front) * n_out, axis=1)
    sel = band >= WALL_CONTOUR_MIN_BAND_PX + band_margin_px
    if np.count_nonzero(sel) * spacing_px < WALL_CONTOUR_MIN_SAMPLES:
        return None
    band = band[sel]
    lo = -np.minimum(window_px, 0.5 * band - band_margin_px)
    hi = np.full(band.shape, float(window_px))
    return _Search(WALL_CONTOUR, np.array([cx, cy]), float(radius), True, pts[sel], n_out[sel],
                   k_out[sel], lo, hi, np.zeros(band.shape), plane_z=z,
                   inner_probe=np.minimum(LEVEL_PROBE_PX, 0.3 * band), anchor_px=pts[sel],
                   anchor_norm=norm[sel], filter_sigma=np.full(int(np.count_nonzero(sel)),
                                                               WALL_FILTER_SIGMA_PX))


def _run_searches(gray, searches: list[_Search]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Sub-pixel edge points (M_i, 2) per search (NaN rows where none), and per sample the
    edge profile's total σ (px, its derivative filter included; NaN when none was measured).

    The samples of one filter scale are searched in one call (one gradient image of the
    flange's bounding box instead of one per contour; each sample with its own polarity, the
    result that of one call per polarity), on ``gray``'s :class:`EdgeField` at that scale when
    ``gray`` is a field; each call measures its own σ.
    """
    if not searches:
        return [], []
    pts = np.vstack([s.points for s in searches])
    normals = np.vstack([s.normals for s in searches])
    curvature = np.concatenate([s.curvature for s in searches])
    lo = np.concatenate([s.lo for s in searches])
    hi = np.concatenate([s.hi for s in searches])
    polarity = np.concatenate([s.polarity for s in searches]).astype(np.intp)
    scales = np.concatenate([s.filter_sigma for s in searches])
    found = np.full(pts.shape, np.nan)
    sigma = np.full(len(pts), np.nan)
    roi = None
    finite = np.all(np.isfinite(pts), axis=1) & np.isfinite(lo) & np.isfinite(hi)
    if isinstance(gray, EdgeField) and finite.any():
        # a field at another scale covers all contours' reach (whichever samples use it in a
        # later pass), with room for the later passes' small pose changes
        reach = float(np.max(np.maximum(np.abs(lo[finite]), np.abs(hi[finite])))) + FIELD_GROW_PX
        x0, y0 = np.floor(pts[finite].min(axis=0) - reach)
        x1, y1 = np.ceil(pts[finite].max(axis=0) + reach) + 1
        roi = (int(x0), int(y0), int(x1), int(y1))
    for scale in np.unique(scales):
        rows = scales == scale
        src = gray.at_scale(scale, roi=roi) if isinstance(gray, EdgeField) else gray
        found[rows], _, sigma[rows] = subpixel_edges(
            src, pts[rows], normals[rows], lo[rows], hi[rows], polarity=polarity[rows],
            smooth_sigma_px=float(scale), curvature_px=curvature[rows], return_sigma=True)
    split = np.cumsum([len(s.points) for s in searches])[:-1]
    return np.split(found, split), np.split(sigma, split)


def gamma_edge_shift(bright_level, dark_level, gamma: float = NOMINAL_GAMMA,
                     iterations: int = 30, counts=None, filter_ratio: float = 0.0) -> np.ndarray:
    """Shift (units of the edge blur σ, towards the dark side) of the gradient maximum of a
    Gaussian-blurred step after a gamma curve, from its encoded levels on both sides.

    With linear levels ``b`` (bright) and ``a = ρ b`` and encoded intensity ``E = L^γ`` the
    maximum of ``|dE/dt|`` sits at ``u = t/σ`` solving
    ``u = (1 − γ)(1 − ρ) φ(u) / (ρ + (1 − ρ)(1 − Φ(u)))``; ``ρ`` is recovered from the encoded
    levels as ``(A / B)^(1/γ)``.  ``u`` is negative when the "dark" side is in fact the brighter.

    ``filter_ratio`` > 0 is the derivative filter's σ in units of the blur σ: the edge finder
    takes the maximum of the *filtered* derivative ``(dE/dt) * G``, which the filter (applied
    after the gamma curve) moves back towards the step — by 4–10 % at the ratios of real
    images, and by different shares at different contrasts, so the unfiltered formula leaves a
    rim-against-hole size error of ≈ 0.01 px (0.05–0.1 mm of depth at 400 mm).  That maximum is
    computed numerically (:func:`_filtered_gamma_shift`).

    Parameters
    ----------
    bright_level, dark_level : array_like, shape (N,)
        Encoded intensities on the nominally bright and dark sides (> 0).
    gamma : float
        Encoding exponent.
    iterations : int
        Most Newton steps.
    counts : sequence of int, optional
        Split of the N edges into consecutive groups (e.g. contours, each > 0) whose Newton
        iterations stop on their own convergence: each group's result is exactly that of a
        call with its edges alone, from one call for all (default: one group).

    Returns
    -------
    ndarray, shape (N,)
    """
    from scipy.special import ndtr

    B = np.maximum(np.asarray(bright_level, dtype=np.float64), 1e-6)
    A = np.maximum(np.asarray(dark_level, dtype=np.float64), 1e-6)
    shape = np.broadcast_shapes(A.shape, B.shape)
    rho = np.ravel((A / B) ** (1.0 / gamma))
    if filter_ratio > 0:
        return _filtered_gamma_shift(rho, gamma, float(filter_ratio)).reshape(shape)
    u = np.zeros_like(rho)
    k = (1.0 - gamma) * (1.0 - rho)
    # Newton on u − T(u) = 0 for the contraction T(u) = k φ(u) / D(u), D = ρ + (1 − ρ)(1 − Φ(u)):
    # T' = T (−u + (1 − ρ) φ / D), and |T'| < 1, so 1 − T' > 0 (the plain fixed-point
    # iteration needs ~30 steps to 1e-12 at a dark/bright ratio of 0.1; Newton 4–5)
    if u.size == 0:
        return u.reshape(shape)
    counts = np.array([u.size] if counts is None else counts, dtype=np.intp)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    group = np.repeat(np.arange(len(counts)), counts)
    # a group stays active while its largest step is ≥ 1e-12 (a NaN step stops it, as 'not
    # max ≥ 1e-12' does); the elementwise arithmetic is the same on any subset of the points
    active = np.ones(len(counts), dtype=bool)
    for _ in range(iterations):
        phi = np.exp(-0.5 * u * u) / np.sqrt(2 * np.pi)
        D = rho + (1.0 - rho) * (1.0 - ndtr(u))
        T = k * phi / D
        step = (u - T) / (1.0 - T * ((1.0 - rho) * phi / D - u))
        u = np.where(active[group], u - step, u)
        active &= np.maximum.reduceat(np.abs(step), starts) >= 1e-12
        if not active.any():
            break
    return u.reshape(shape)


#: Filter-ratio step of :func:`_filtered_gamma_shift`'s tables, and their log ρ grid; the
#: largest ratio (the fine filter over the smallest blur :func:`_filter_ratio` assumes); the
#: Gauss–Hermite node counts up to ratio 1.5 and beyond (the integrand's scale in the nodes
#: grows with the ratio).  Against a brute-force profile: < 1e-4 blur σ up to ratio 2.6.
_SHIFT_RATIO_STEP = 0.05
_SHIFT_LOG_RHO = np.linspace(math.log(1e-4), 0.0, 161)
_SHIFT_MAX_RATIO = FINE_FILTER_SIGMA_PX / MIN_PRE_FILTER_BLUR_PX
_SHIFT_NODES = (80, 250)


def _filtered_gamma_shift(rho: np.ndarray, gamma: float, filter_ratio: float) -> np.ndarray:
    """:func:`gamma_edge_shift` for a derivative filter of ``filter_ratio`` blur σ: the
    maximum over u of ``D(u) = −∫ E′(u + r x) φ(x) dx`` (Gauss–Hermite), by interpolation in
    tables over log ρ made once per (γ, ratio step); ρ > 1 mirrors to −shift(1/ρ)."""
    r = min(max(filter_ratio, 0.0), _SHIFT_MAX_RATIO)
    k = int(r // _SHIFT_RATIO_STEP)
    w = r / _SHIFT_RATIO_STEP - k
    flip = rho > 1.0
    x = np.log(np.clip(np.where(flip, 1.0 / np.maximum(rho, 1e-300), rho), 1e-4, 1.0))
    lo = np.interp(x, _SHIFT_LOG_RHO, _shift_table(round(gamma, 9), k))
    hi = np.interp(x, _SHIFT_LOG_RHO, _shift_table(round(gamma, 9), k + 1)) if w > 0 else lo
    u = (1.0 - w) * lo + w * hi
    u = np.where(np.isfinite(rho), u, np.nan)
    return np.where(flip, -u, u)


@functools.lru_cache(maxsize=256)
def _shift_table(gamma: float, ratio_index: int) -> np.ndarray:
    """Shift (blur σ) of the filtered derivative's maximum at each ``_SHIFT_LOG_RHO``."""
    from scipy.special import ndtr

    r = ratio_index * _SHIFT_RATIO_STEP
    nodes, weights = _hermite_nodes(_SHIFT_NODES[0] if r <= 1.5 else _SHIFT_NODES[1])
    rho = np.exp(_SHIFT_LOG_RHO)[:, None, None]
    rows = np.arange(len(_SHIFT_LOG_RHO))

    def vertex(grid, h):  # parabolic vertex of the filtered strength around its best node
        v = grid[:, :, None] + r * nodes[None, None, :]
        L = rho + (1.0 - rho) * (1.0 - ndtr(v))
        s = (L ** (gamma - 1.0) * np.exp(-0.5 * v * v)) @ weights  # ∝ −dE/du (ρ < 1)
        i = np.clip(np.argmax(s, axis=1), 1, grid.shape[1] - 2)
        y0, y1, y2 = s[rows, i - 1], s[rows, i], s[rows, i + 1]
        den = y0 - 2.0 * y1 + y2
        off = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
        return grid[rows, i] + off * h

    # the maximum lies in [0, 1.5) blur σ for ρ ≥ 1e-4 and γ ≥ 0.3; a coarse vertex, then a
    # fine one (the parabola's error falls with h², < 1e-6 σ at h = 0.01)
    coarse = vertex(np.broadcast_to(np.arange(-0.2, 1.85, 0.1), (len(rows), 21)), 0.1)
    out = vertex(coarse[:, None] + 0.01 * np.arange(-4, 5)[None, :], 0.01)
    out[-1] = 0.0  # ρ = 1: no edge, no shift
    return out


def _circular_smooth(values: np.ndarray, length: int) -> np.ndarray:
    """Moving average over a closed contour (wraps around)."""
    n = values.size
    if n < 2 * length or length <= 1:
        return values
    pad = np.concatenate([values[-length:], values, values[:length]])
    return np.convolve(pad, np.ones(length) / length, mode="same")[length:-length]


def _sample_gray(gray, points):
    from scipy.ndimage import map_coordinates

    return map_coordinates(gray, [points[:, 1], points[:, 0]], order=1, mode="nearest")


def _filter_ratio(edge_sigma_px, filter_sigma_px) -> np.ndarray:
    """The derivative filter's σ in units of the blur before it (optics and pixel area), from
    the measured total σ of the edge profile (arrays); the blur is taken as ≥ 0.5 px (pixel
    area alone gives 0.29) so a poor width measurement cannot make the ratio extreme; 0 (the
    unfiltered model) where the width is unknown."""
    total = np.asarray(edge_sigma_px, dtype=np.float64)
    scale = np.asarray(filter_sigma_px, dtype=np.float64)
    blur_sq = np.maximum(np.where(np.isfinite(total), total, 0.0) ** 2 - scale ** 2,
                         MIN_PRE_FILTER_BLUR_PX ** 2)
    return np.where(np.isfinite(total), scale / np.sqrt(blur_sq), 0.0)


def _clipped_edges(gray, points, bright_values, counts) -> tuple[list, list, list]:
    """Edge samples with a clipped bright side (see ``SATURATED_MIN_PIXELS``), per contour
    (``counts`` consecutive rows of ``points`` (M, 2), the found samples; ``bright_values``
    (3, M) their bright-side level probes): the mask of those to leave out, how many are left
    out and how many are kept (a contour clipped nearly all round keeps them)."""
    n = len(counts)
    none = ([np.zeros(c, dtype=bool) for c in counts], [0] * n, [0] * n)
    if len(points) == 0:
        return none
    # the flange's bounding box with the probes' reach: a clipped face shows many pixels at
    # the clip level there, an unclipped one a few at its noisy maximum
    h, w = gray.shape
    x0, y0 = np.floor(points.min(axis=0) - 3 * LEVEL_PROBE_PX).astype(int)
    x1, y1 = np.ceil(points.max(axis=0) + 3 * LEVEL_PROBE_PX + 1).astype(int)
    box = gray[max(y0, 0):min(y1, h), max(x0, 0):min(x1, w)]
    if box.size == 0:
        return none
    top = float(box.max())
    if top < SATURATED_GREY or np.count_nonzero(box >= top - 0.25) < SATURATED_MIN_PIXELS:
        return none
    near = np.median(bright_values, axis=0) >= top - SATURATED_MARGIN
    drop, left_out, kept = [], [], []
    for part in np.split(near, np.cumsum(counts)[:-1]):
        n_clipped = int(np.count_nonzero(part))
        if part.size - n_clipped >= SATURATED_KEEP_FRACTION * part.size:
            drop.append(part)
            left_out.append(n_clipped)
            kept.append(0)
        else:
            drop.append(np.zeros(part.size, dtype=bool))
            left_out.append(0)
            kept.append(n_clipped)
    return drop, left_out, kept


def _observation(camera, gray, searches, edge_points, image_name,
                 edge_sigma_px=None) -> FlangeObservation:
    contours, shapes = [], []
    # levels averaged over a few pixels along the normal, then smoothed along the contour
    # (they vary slowly; single-pixel reads would add their noise to the model); all probes of
    # all contours are read in one interpolation call
    oks = [np.all(np.isfinite(pts), axis=1) for pts in edge_points]
    found_pts = [pts[ok] for pts, ok in zip(edge_points, oks)]
    found_normals = [s.normals[ok] for s, ok in zip(searches, oks)]
    # levels at d, d + 1, d + 2 px (d = LEVEL_PROBE_PX) on both sides; on the bright side of
    # the back rim, which is the wall band, d is smaller and the steps scale with it
    steps = np.arange(3.0)[:, None] / LEVEL_PROBE_PX
    levels = []
    if found_pts and sum(len(p) for p in found_pts):
        P = np.vstack(found_pts)
        N = np.vstack(found_normals)
        inner = np.concatenate([(np.full(len(s.points), LEVEL_PROBE_PX) if s.inner_probe is None
                                 else s.inner_probe)[ok] for s, ok in zip(searches, oks)])
        outer = np.full(len(P), LEVEL_PROBE_PX)
        probe_d = np.concatenate([-(inner + steps * inner), outer + steps * outer])  # (6, M)
        probes = P[None, :, :] + probe_d[:, :, None] * N[None, :, :]  # (6, M, 2)
        values = _sample_gray(gray, probes.reshape(-1, 2)).reshape(6, len(P))
        levels = np.split(values, np.cumsum([len(p) for p in found_pts])[:-1], axis=1)
    # the edge shifts of all contours in one call (each contour's Newton iteration still stops
    # on its own convergence), then smoothed contour by contour
    counts = [len(p) for p in found_pts]
    if levels:
        bright, dark = values[:3].mean(axis=0), values[3:].mean(axis=0)
        # each found point's filter ratio (few distinct values: one per filter scale)
        if edge_sigma_px is None:
            point_ratio = np.zeros(len(bright))
        else:
            point_ratio = np.concatenate([_filter_ratio(sig[ok], s.filter_sigma[ok])
                                          for sig, s, ok in zip(edge_sigma_px, searches, oks)])
        # one call per filter ratio, each contour's points a group of their own (the plain
        # model's Newton iteration stops per group: one contour's NaN level cannot stop others)
        contour_of = np.repeat(np.arange(len(counts)), counts)
        flat = np.empty(len(bright))
        for r in np.unique(point_ratio):
            rows = point_ratio == r
            groups = np.bincount(contour_of[rows], minlength=len(counts))
            flat[rows] = gamma_edge_shift(bright[rows], dark[rows], filter_ratio=float(r),
                                          counts=groups[groups > 0])
        shifts = np.split(flat, np.cumsum(counts)[:-1])
    drop, left_out, kept = (_clipped_edges(gray, P, values[:3], counts) if levels
                            else ([np.zeros(0, dtype=bool)] * len(edge_points),
                                  [0] * len(edge_points), [0] * len(edge_points)))
    edge_points = list(edge_points)
    clipped_px = [None] * len(edge_points)
    for i, pts in enumerate(edge_points):
        ok = oks[i]
        shape = np.full(len(pts), np.nan)
        if ok.any():
            # the left-out samples' shifts must not leak into their neighbours' smoothing
            keep = ~drop[i]
            rows = np.flatnonzero(ok)
            shape[rows[keep]] = _circular_smooth(shifts[i][keep], LEVEL_SMOOTH_SAMPLES)
            if drop[i].any():
                clipped_px[i] = pts[rows[drop[i]]].copy()
                edge_points[i] = pts = pts.copy()
                pts[rows[drop[i]]] = np.nan
        shapes.append(shape)
    finite = np.concatenate([sh[np.isfinite(sh)] for sh in shapes]) if shapes else np.empty(0)
    # scale so that the fitted offset reads as the median edge shift (px)
    scale = float(np.median(np.abs(finite))) if finite.size else 1.0
    scale = scale if scale > 1e-9 else 1.0
    # undistort all contours' points in one call (the lens model's Newton iterations are the
    # cost), then split
    all_px = np.vstack(edge_points) if edge_points else np.empty((0, 2))
    ok = np.all(np.isfinite(all_px), axis=1)
    all_norm = np.full(all_px.shape, np.nan)
    if ok.any():
        # each edge point lies within a few px of its search's model point, whose normalised
        # coordinates are known: the undistortion starts there
        anchors = [(s.anchor_px, s.anchor_norm) if s.anchor_px is not None
                   else (np.full((len(p), 2), np.nan),) * 2 for s, p in zip(searches, edge_points)]
        anchor_px = np.vstack([a for a, _ in anchors])[ok]
        start = (np.vstack([n for _, n in anchors])[ok] + camera.pinhole_normalize(all_px[ok])
                 - camera.pinhole_normalize(anchor_px))
        all_norm[ok] = camera.undistort(all_px[ok], start=start)
    good = np.all(np.isfinite(all_norm), axis=1)
    all_jac = np.full((len(all_px), 2, 2), np.nan)
    if good.any():
        all_jac[good] = camera.distort_jacobian(all_norm[good])
    bounds = np.cumsum([len(p) for p in edge_points])[:-1]
    for s, pts, shape, norm, jac, n_out, n_kept, out_px in zip(
            searches, edge_points, shapes, np.split(all_norm, bounds), np.split(all_jac, bounds),
            left_out, kept, clipped_px):
        c = make_contour_edges(camera, s.name, s.center_xy, s.radius, pts,
                               s.bright_inside, offset_weight=shape / scale,
                               points_norm=norm, jac_px_from_norm=jac, plane_z_mm=s.plane_z,
                               tip=s.tip)
        contours.append(replace(c, clipped_left_out=n_out, clipped_kept=n_kept,
                                clipped_px=out_px) if n_out or n_kept else c)
    blur = _rim_blur_px(searches, edge_sigma_px, oks, bright, dark) if levels else math.nan
    return FlangeObservation(image_name, tuple(c for c in contours if c.n_points > 0), np.nan,
                             blur_sigma_px=blur, offset_shape_scale=scale if finite.size
                             else math.nan)


def _rim_blur_px(searches, edge_sigma_px, oks, bright, dark) -> float:
    """The pre-filter blur σ (px) from the edge width measured at the rim's samples (the edge
    finder's median over all samples searched at the same filter scale, the rim's most of
    them; :func:`_blur_from_width` at the rim's median filter scale and dark/bright ratio); nan
    without one.  ``bright``, ``dark``: the level probes of all found points, contour after
    contour."""
    if edge_sigma_px is None:
        return math.nan
    at = 0
    for s, sig, ok in zip(searches, edge_sigma_px, oks):
        n = int(np.count_nonzero(ok))
        if s.name == "outer":
            width, scale = sig[ok], s.filter_sigma[ok]
            use = np.isfinite(width)
            if not use.any():
                return math.nan
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.median((dark[at:at + n][use] / bright[at:at + n][use])
                                ** (1.0 / NOMINAL_GAMMA))
            return _blur_from_width(float(np.median(width[use])), float(np.median(scale[use])),
                                    float(rho))
        at += n
    return math.nan


def predicted_edge_offset_px(observation: FlangeObservation) -> float:
    """The common edge offset (px) that the rim's measured blur and the gamma model predict
    (``blur_sigma_px · offset_shape_scale``), independent of where the contours lie; nan when
    either is unknown.  Its uncertainty: :func:`predicted_offset_std_px`."""
    return float(observation.blur_sigma_px * observation.offset_shape_scale)


def predicted_offset_std_px(flange: FlangeModel) -> float:
    """1σ (px) of :func:`predicted_edge_offset_px` for this flange (``PREDICTED_OFFSET_STD_PX``,
    or ``PREDICTED_OFFSET_STD_WALL_PX`` when its side wall shows)."""
    return PREDICTED_OFFSET_STD_WALL_PX if flange.thickness > 0 else PREDICTED_OFFSET_STD_PX


def _edge_width_px(rho: float, blur_px: float, filter_px: float,
                   gamma: float = NOMINAL_GAMMA) -> float:
    """The width (px) that the edge finder measures (the log-parabola through its filtered
    derivative at the peak and ±1 px, :func:`~flangecal.vision.edges.subpixel_edges`) on a
    Gaussian-blurred step of linear dark/bright ratio ``rho`` after a gamma curve.  For a
    linear camera it is √(blur² + filter²); the gamma curve skews the profile and widens it,
    by 1–8 % at rim contrasts (ρ 0.6–0.05)."""
    from scipy.special import ndtr

    r = filter_px / blur_px
    nodes, weights = _hermite_nodes(_SHIFT_NODES[0] if r <= 1.5 else _SHIFT_NODES[1])
    peak = float(_filtered_gamma_shift(np.array([rho]), gamma, r)[0])
    v = (peak + np.array([-1.0, 0.0, 1.0]) / blur_px)[:, None] + r * nodes[None, :]
    L = rho + (1.0 - rho) * (1.0 - ndtr(v))
    s_minus, s_peak, s_plus = (L ** (gamma - 1.0) * np.exp(-0.5 * v * v)) @ weights
    ratio = s_minus * s_plus / (s_peak * s_peak)
    return float(np.sqrt(-1.0 / np.log(ratio))) if 0.0 < ratio < 1.0 else math.nan


@functools.lru_cache(maxsize=4)
def _hermite_nodes(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss–Hermite (probabilists') nodes and weights normalised to sum 1."""
    nodes, weights = np.polynomial.hermite_e.hermegauss(n)
    return nodes, weights / weights.sum()


def _blur_from_width(width_px: float, filter_px: float, rho: float) -> float:
    """The pre-filter blur σ (px) whose gamma-encoded step (:func:`_edge_width_px`) the edge
    finder would measure ``width_px`` wide; at least ``MIN_PRE_FILTER_BLUR_PX``; nan for a
    width or ratio that does not describe an edge.  The gamma curve's widening factor
    ``W / √(blur² + filter²)`` changes slowly with the blur, so a fixed-point iteration on it
    converges to 1e-4 px in 2–4 evaluations."""
    if not (np.isfinite(width_px) and np.isfinite(rho) and 0.0 < rho < 1.0 and width_px > 0):
        return math.nan
    floor = MIN_PRE_FILTER_BLUR_PX ** 2
    blur = math.sqrt(max(width_px ** 2 - filter_px ** 2, floor))
    for _ in range(8):
        widening = _edge_width_px(rho, blur, filter_px) / math.hypot(blur, filter_px)
        if not np.isfinite(widening):
            return math.nan
        new = math.sqrt(max((width_px / widening) ** 2 - filter_px ** 2, floor))
        if abs(new - blur) < 1e-4:
            return new
        blur = new
    return blur


# --------------------------------------------------------------------------------------------
def _coarse_edges(gray, camera: CameraModel, flange: FlangeModel, det: Detection):
    """Sub-pixel edges around the detector's coarse ellipses: {name: (N, 2) px}."""
    out = {}
    radii = {name: r for name, _, r in flange.circles()}
    for name in ["outer"] + [h for h in det.holes]:
        if name not in radii:
            continue
        ellipse = det.outer if name == "outer" else det.holes[name]
        pts, n_out, k_out = ellipse_samples(ellipse, spacing_px=SAMPLE_SPACING_PX)
        bright_inside = name == "outer"
        normals = n_out if bright_inside else -n_out
        curvature = k_out if bright_inside else -k_out
        # rim of a thick flange: the wall may be brighter or darker than the face
        polarity = 0 if (bright_inside and flange.thickness > 0) else 1
        window = min(COARSE_WINDOW_PX, 0.45 * float(ellipse[3]))
        found, _ = subpixel_edges(gray, pts, normals, -window, window, polarity=polarity,
                                  smooth_sigma_px=EDGE_FILTER_SIGMA_PX, curvature_px=curvature)
        found = found[np.all(np.isfinite(found), axis=1)]
        if len(found) >= 8:
            out[name] = found
    return out


def _detector_edges(flange: FlangeModel, det: Detection) -> dict:
    """The detector's sub-pixel contour points of the model's circles: {name: (N, 2) px}."""
    radii = {name for name, _, _ in flange.circles()}
    out = {}
    for name, pts in det.contour_points.items():
        if name not in radii or pts is None:
            continue
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) >= 8:
            out[name] = pts
    return out


def _conics_from_edges(camera: CameraModel, edges: dict, geometric: bool = True) -> dict:
    """Conics (normalised coordinates) of the sub-pixel edges of each contour.

    ``geometric``: robust orthogonal-distance refinement (``refine_conic``), for the paper
    method's result.  Otherwise an algebraic fit with three rounds of 3.5σ (MAD) Sampson-distance
    rejection: enough to start the refined fit, at a fraction of the cost.
    """
    conics = {}
    # one undistortion call for all contours (its Newton iterations are the cost), then split
    names = list(edges)
    if not names:
        return conics
    all_norm = camera.undistort(np.vstack([edges[n] for n in names]))
    split = np.split(all_norm, np.cumsum([len(edges[n]) for n in names])[:-1])
    usable = [(name, xn[np.all(np.isfinite(xn), axis=1)]) for name, xn in zip(names, split)]
    usable = [(name, xn) for name, xn in usable if len(xn) >= 8]
    if not geometric:
        # the rounds of all contours at once (the same conics as contour by contour)
        for (name, _), C in zip(usable, fit_conics_trimmed([xn for _, xn in usable])):
            if C is not None:
                conics[name] = C
        return conics
    for name, xn in usable:
        try:
            C, _ = refine_conic(xn, fit_conic(xn))
        except (DegenerateError, InputError, ValueError, np.linalg.LinAlgError):
            continue
        conics[name] = C
    return conics


def _holes_test_weak(paper: PaperPose) -> bool:
    """The paper's all-holes test barely prefers one branch (hole RMS within
    ``WEAK_HOLES_RATIO`` of each other)."""
    rms = np.sort(np.asarray(paper.hole_rms_mm, dtype=np.float64))
    return not rms[1] >= WEAK_HOLES_RATIO * rms[0]


def _paper_stage(gray, camera, flange, det, image_name, decide_anyway: bool = False):
    """Paper pose from sub-pixel conics; returns (PaperPose, coarse edges, undecided flag).

    With ``decide_anyway`` a choice between the two circle-pose solutions that the paper's
    tests cannot make reliably is forced (``ambiguity_mm = 0``) and flagged, so that the
    refined fit can try both.
    """
    if decide_anyway:
        # the refined fit only needs a start: the detector's own sub-pixel contour points
        # (found on the same gradient) serve, without searching the contours again
        edges = _detector_edges(flange, det)
    else:
        edges = _coarse_edges(gray, camera, flange, det)
    conics = _conics_from_edges(camera, edges, geometric=not decide_anyway)
    if "outer" not in conics:
        raise DetectionError(f"image '{image_name}': no sub-pixel edges found on the flange rim.")
    try:
        paper = paper_flange_pose(conics, flange)
        # a decisive test (the pin's |OO1| or all holes' fit) settles the branch; where it is
        # wrong the refined holes say so (``_check_holes`` tries the other branch), and where
        # the branches are close both are fitted anyway (``CLOSE_BRANCHES_DEG``), and so they
        # are when the all-holes test is weak (``WEAK_HOLES_RATIO``)
        undecided = paper.ambiguous or paper.selection not in ("pin_distance", "all_holes")
    except DetectionError as exc:
        if not decide_anyway or "cannot tell" not in str(exc):
            raise DetectionError(f"image '{image_name}': {exc}") from None
        paper = paper_flange_pose(conics, flange, ambiguity_mm=0.0)
        undecided = True
    return paper, edges, undecided


class _HolesDisagree(DetectionError):
    """A pose refused because the holes' edges disagree with it (:func:`_check_holes`,
    :func:`_check_lit_holes`): the detection's start may be at fault, so the rim-first
    detection is asked (see :func:`estimate_flange_pose`).  Not a near tie of the branches
    (:func:`_check_tie`): the rim-first search does not decide the branch, and its first
    passes' scores would decide what the tie left open."""


def estimate_flange_pose(image, camera: CameraModel, flange: FlangeModel,
                         method: str = "refined", image_name: str = "") -> FlangePose:
    """Estimate the flange pose in one image.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, 3)
        Grey or BGR image (uint8/uint16/float on a 0–255 scale) of the size of ``camera``.
    camera : CameraModel
        Intrinsics and distortion.
    flange : FlangeModel
        The flange geometry (holes, outer diameter, side-wall thickness).
    method : {"refined", "paper"}
        ``"paper"``: the paper's closed-form pose from the contours' conics; ``"refined"``: the
        robust maximum-likelihood fit of all edge points started from it.
    image_name : str
        Used in error messages and stored in the result.

    Returns
    -------
    FlangePose

    Raises
    ------
    InputError
        Unknown ``method``, or the image size differs from the intrinsics.
    DetectionError
        The flange, its pin or enough bolt holes were not found, or the holes' edges disagree
        with every pose fitted (its spin or branch cannot be trusted).
    DegenerateError
        Too few edge points for the fit.

    Convention
    ----------
    See the module docstring: mm, camera frame, left-perturbation covariance, 1σ in deg/mm.
    """
    if method not in METHODS:
        raise InputError(f"method '{method}' is unknown, expected 'paper' or 'refined'.")
    name = image_name or "image"
    gray = to_gray(image)
    camera.check_image_size(gray.shape, name)
    try:
        # the grey image is converted and checked once (detect_flange would repeat it)
        det = _detect_gray(gray, flange, BORDER_MARGIN_PX, source=image, camera=camera)
    except DetectionError as exc:
        msg = str(exc)
        raise DetectionError(msg if name in msg else f"image '{name}': {msg}") from None
    # the detector's gradient field of the flange region serves every edge search (same
    # result as filtering the grey image again, a fraction of the time)
    edge_src = det.edge_field if det.edge_field is not None else det.gray
    rim_first = det.rim_first_starts is not None
    if rim_first and method == "paper":
        raise DetectionError(
            f"image '{name}': the holes were found only as edge patterns around the rim (the "
            f"rim-first search), not as hole ellipses, which the paper's method needs; the "
            f"refined method fits this image.")
    if rim_first:
        # the holes were placed from the rim's pose, not measured: no paper pose from their
        # conics; the refined fits start from both branches of the rim at their best spins
        paper, coarse, undecided = None, {}, True
        start, start_other = det.rim_first_starts[0], det.rim_first_starts[-1]
    else:
        paper, coarse, undecided = _paper_stage(edge_src, camera, flange, det, name,
                                                decide_anyway=method == "refined")
        start, start_other = (paper.flange2cam, paper.alternative)
    if method == "paper":
        found = ["outer"] + [h for h in det.holes]
        missing = tuple(det.missing)
        contours = []
        circles = {n: (c, r) for n, c, r in flange.circles()}
        for n, pts in coarse.items():
            c, r = circles[n]
            contours.append(make_contour_edges(camera, n, c, r, pts, n == "outer"))
        obs = FlangeObservation(name, tuple(contours), np.nan)
        res = PreparedEdges(obs).residuals(paper.flange2cam)
        T = paper.flange2cam
        _check_rim_visible(det, edge_src, camera, flange, T, name)
        nan6 = np.full((6, 6), np.nan)
        return FlangePose(image=name, flange2cam=T, cov6=nan6, normal_cam=T[:3, 2].copy(),
                          center_cam_mm=T[:3, 3].copy(), std=pose_std_deg_mm(T, nan6),
                          rms_px=float(np.sqrt(np.mean(res ** 2))) if res.size else float("nan"),
                          alternative=paper.alternative, method="paper", missing_holes=missing,
                          observation=obs, edge_offset_px=0.0, paper=paper)

    try:
        return _refined_pose(edge_src, camera, flange, det, paper, start, start_other,
                             undecided, name)
    except _HolesDisagree as exc:
        if rim_first:
            raise
        refusal = exc
    # A second opinion on the holes: a lit inner wall leaves each hole a crescent or a dark
    # half whose blob lies off the hole's centre, and the blobs' pattern can then put the spin
    # degrees off, beyond the spin check's reach (seen on ray-traced views lit by a lamp
    # beside the camera). The rim-first search places the holes from the rim's pose and the
    # image's edges over the whole turn instead; its pose must pass the same checks.
    try:
        det_rim = detect_rim_first(gray, flange, camera, BORDER_MARGIN_PX, source=image,
                                   regions=det.coarse_regions)
        starts = det_rim.rim_first_starts
        edge_rim = det_rim.edge_field if det_rim.edge_field is not None else det_rim.gray
        pose = _refined_pose(edge_rim, camera, flange, det_rim, None, starts[0],
                             starts[-1], True, name)
    except (DetectionError, DegenerateError) as exc:
        logger.debug("the rim-first second opinion failed too: %s", exc)
        raise DetectionError(str(refusal)) from None
    logger.debug("%s; the rim-first detection's pose passes the checks", refusal)
    return replace(pose, rim_first_second_opinion=True)


def _refined_pose(edge_src, camera: CameraModel, flange: FlangeModel, det: Detection,
                  paper: PaperPose | None, start, start_other, undecided: bool,
                  name: str) -> FlangePose:
    """The refined pose (steps 3–5 of the module docstring) from a detection ``det`` and its
    start poses: ``start`` (the paper pose or the rim-first search's best branch) and
    ``start_other`` (the other circle-pose branch)."""
    rim_first = det.rim_first_starts is not None
    found = ["outer"] + [h for h in det.holes]
    missing = tuple(det.missing)
    fit = _first_pass(det.gray, edge_src, camera, flange, found, start, 0.0, name)
    alternative = start_other
    # Near a frontal view the two branches are only about twice the tilt apart and the paper's
    # pin-distance test can pick the wrong one with confidence (seen on rendered 1024×768
    # thick-flange views at 6° tilt: 12° normal error).  There, when the paper's tests could
    # not choose, and when its all-holes test is weak (the pin alone decided), both branches
    # are fitted and the one whose edges agree better (robust scale of all residuals, then
    # inlier share) is kept.
    close = (angle_between_deg(start[:3, 2], start_other[:3, 2])
             < CLOSE_BRANCHES_DEG or paper is None or _holes_test_weak(paper))
    def tight_pass(first: RefinedPose) -> RefinedPose:
        return _tight_pass(det.gray, edge_src, camera, flange, found, first, name)

    tight = None
    tie = None  # (the losing branch's fit, both scores, the normals' angle) of a near tie
    if undecided or close:
        # the second branch stops early where its warm-up shows it loses clearly (None)
        clear_loss = max(BRANCH_CLEAR_RATIO, 1.0) * _fit_score(fit) / WARMUP_SCORE_FLOOR
        try:
            other = _first_pass(det.gray, edge_src, camera, flange, found, start_other,
                                0.0, name, abandon_score=clear_loss)
        except FitAbandoned as exc:
            logger.debug("image '%s': the other branch's warm-up scores %.4f px (>= %.4f): "
                         "the first branch is kept", name, exc.score, clear_loss)
            other = None
        # a side wall brighter than the face can pull the rim's start (and both branches)
        # several degrees off near a frontal view; the holes are not affected by it
        def hole_checked(first: RefinedPose) -> tuple[RefinedPose, float]:
            if flange.thickness <= 0:
                return first, math.nan
            return _check_hole_pattern(det.gray, edge_src, camera, flange, found, first, name)

        score_fit = _fit_score(fit)
        score_other = math.inf if other is None else _fit_score(other)
        same = other is not None and angle_between_deg(fit.flange2cam[:3, 2],
                                                       other.flange2cam[:3, 2]) \
            < SAME_SOLUTION_DEG
        logger.debug("image '%s': both branches' first passes score %.4f and %.4f px",
                     name, score_fit, score_other)
        # The first passes (one warm-up fit, one rejection round) may overturn a decisive
        # choice of the paper's tests only through the tight passes' close call: on a
        # near-frontal ray-traced view with lit bores the wrong branch (25° off) scored half
        # the right one's there, while both tight passes scored alike and the common points
        # chose right.
        overturns = (score_other < score_fit and not undecided and paper is not None
                     and not same)
        if same or (max(score_fit, score_other) >= BRANCH_CLEAR_RATIO
                    * min(score_fit, score_other) and not overturns):
            if score_other < score_fit:
                fit, alternative = other, start
            fit, _ = hole_checked(fit)
        else:
            # a close call: the first pass's points and scores differ between the branches
            # (each searched along its own contours); judge both refined poses on the same
            # points, all edges either branch found (the back-rim contour included)
            checked_fit, holes_fit = hole_checked(fit)
            checked_other, holes_other = hole_checked(other)
            tight_fit = tight_pass(checked_fit)
            tight_other = tight_pass(checked_other)
            score_fit = _cross_score(tight_fit, tight_other)
            score_other = _cross_score(tight_other, tight_fit)
            if flange.thickness <= 0:
                # the holes-only fits of the tight poses (a thick flange's come from
                # _check_hole_pattern above)
                holes_fit, holes_other = (_holes_only_score(det.gray, edge_src, camera, flange,
                                                            found, t, name)
                                          for t in (tight_fit, tight_other))
            # the rim's conic fits both branches by construction, and a side wall that merges
            # with the face into one silhouette (both clipped, or as bright) can make the
            # wrong one fit the rim better; the holes cannot be fitted at the wrong branch
            by_holes = (holes_fit > HOLE_BRANCH_RATIO * holes_other
                        or holes_other > HOLE_BRANCH_RATIO * holes_fit)
            if by_holes:
                logger.debug("image '%s': the holes decide the branch (holes-only scores "
                             "%.3f and %.3f px)", name, holes_fit, holes_other)
            if (holes_fit > HOLE_BRANCH_RATIO * holes_other if by_holes
                    else score_other < score_fit):
                tight, alternative = tight_other, start
            else:
                tight = tight_fit
            # a near tie between solutions further apart than their own stated uncertainty:
            # the holes (below) must tell them apart, or the image is refused
            apart = angle_between_deg(tight_fit.flange2cam[:3, 2], tight_other.flange2cam[:3, 2])
            logger.debug("image '%s': close call, cross scores %.4f and %.4f, holes-only %.3f "
                         "and %.3f px, normals %.1f° apart", name, score_fit, score_other,
                         holes_fit, holes_other, apart)
            stated = max(pose_std_deg_mm(t.flange2cam, t.cov6)["normal_deg"]
                         for t in (tight_fit, tight_other))
            # the whole contours' call not clear while the holes alone clearly prefer the
            # losing branch: the evidence conflicts, and the image is refused
            holes_won, holes_lost = ((holes_other, holes_fit) if tight is tight_other
                                     else (holes_fit, holes_other))
            if (not by_holes and holes_won > HOLE_CONFLICT_RATIO * holes_lost
                    and max(score_fit, score_other) < BRANCH_CLEAR_RATIO * min(score_fit,
                                                                               score_other)
                    and apart >= max(SAME_SOLUTION_DEG, 3.0 * stated)):
                raise DetectionError(
                    f"image '{name}': the two circle-pose solutions, whose normals are "
                    f"{apart:.1f}° apart, are told apart one way by the whole contours (scores "
                    f"{min(score_fit, score_other):.3f} and {max(score_fit, score_other):.3f}) "
                    f"and the other way by the holes alone ({holes_lost:.3f} and "
                    f"{holes_won:.3f} px), so the face's tilt cannot be told; a view tilted "
                    f"further from the line of sight tells them apart.")
            if (not by_holes and apart >= max(SAME_SOLUTION_DEG, 3.0 * stated)
                    and max(score_fit, score_other)
                    < (BRANCH_AMBIGUOUS_RATIO_RIM_FIRST if rim_first
                       else BRANCH_AMBIGUOUS_RATIO) * min(score_fit, score_other)):
                tie = (tight_fit if tight is tight_other else tight_other,
                       min(score_fit, score_other), max(score_fit, score_other), apart)
    fit = tight if tight is not None else tight_pass(fit)
    fit = _check_spin(det.gray, edge_src, camera, flange, found, fit, name)
    kept = fit
    fit, alternative = _check_holes(det.gray, edge_src, camera, flange, found, fit, alternative,
                                    name)
    ratio = _hole_interior_ratio(det.gray, camera, flange, found, fit.flange2cam)
    if tie is not None:
        _check_tie(edge_src, camera, flange, found, tie, name,
                   lit=ratio >= LIT_BORES_NOTE_RATIO, switched=fit is not kept)
    before = fit
    fit, held = _refit_lit_holes(det.gray, camera, flange, found, fit, ratio)
    _check_lit_holes(edge_src, camera, flange, found, fit, ratio, name)
    T = fit.flange2cam
    _check_rim_visible(det, edge_src, camera, flange, T, name)
    return FlangePose(image=name, flange2cam=T, cov6=fit.cov6, normal_cam=T[:3, 2].copy(),
                      center_cam_mm=T[:3, 3].copy(), std=pose_std_deg_mm(T, fit.cov6),
                      rms_px=fit.rms_px, alternative=alternative, method="refined",
                      missing_holes=missing, observation=fit.observation,
                      edge_offset_px=fit.edge_offset_px, sigma_px=fit.sigma_px, paper=paper,
                      hole_edge_offset_px=None if fit is before else fit.hole_edge_offset_px,
                      tip_edge_offset_px=_tip_offset_of(fit.observation) or None,
                      hole_interior_ratio=ratio, holes_found_rim_first=rim_first,
                      edge_offset_held=held, **_clipped_summary(fit.observation))


def clipped_note(pose, image: str | None = None) -> str | None:
    """One sentence for a pose whose face was clipped (saturated) along some of its edges
    (``FlangePose.clipped_edge_fraction`` > 0), None otherwise; ``image`` names the image
    (default ``pose.image``)."""
    fraction = getattr(pose, "clipped_edge_fraction", 0.0) or 0.0
    if not fraction > 0:
        return None
    kept = getattr(pose, "clipped_kept_fraction", 0.0) or 0.0
    name = pose.image if image is None else image
    text = (f"image '{name}': the face is clipped (saturated) along {_share(fraction)} of its "
            f"edge samples")
    if kept > 0:
        left = fraction - kept
        done = (f"{_share(left)} were left out, and {_share(kept)} kept because their contours "
                f"are clipped nearly all round" if left > 0 else
                "kept because their contours are clipped nearly all round")
        return (f"{text}; {done}: those bias the pose by an amount that cannot be measured "
                f"(expected an exposure that keeps the face below full scale).")
    return (f"{text}; those were left out and the pose rests on the others (a lower exposure "
            f"would keep them all).")


def pose_notes(pose, image: str | None = None) -> list[str]:
    """The sentences a user should read beside a pose (none for an ordinary one): a face
    clipped along some edges (:func:`clipped_note`), and bores lit nearly to the face's level
    (``LIT_BORES_NOTE_RATIO``), whose distance is far less certain, or biased beyond its stated
    σ where the edge offset could not be held (``edge_offset_held``).  ``image`` names the
    image (default ``pose.image``)."""
    name = pose.image if image is None else image
    notes = []
    clipped = clipped_note(pose, image=name)
    if clipped:
        notes.append(clipped)
    ratio = getattr(pose, "hole_interior_ratio", math.nan)
    if ratio >= LIT_BORES_NOTE_RATIO:
        if getattr(pose, "rim_first_second_opinion", False):
            found = (" (the holes' blobs led to poses their edges refused: they were placed "
                     "from the rim and the pattern of their edges)")
        elif getattr(pose, "holes_found_rim_first", False):
            found = (" (no hole shows as a blob: they were found from the rim and the pattern "
                     "of their edges)")
        else:
            found = ""
        if getattr(pose, "edge_offset_held", False):
            effect = ("their weak edges cannot fix the distance, which rests on the rim alone "
                      "instead (with the edge offset the camera's response implies: the blur's "
                      "for a gamma-encoded camera, none for a linear one), so it is several "
                      "times less certain than with dark bores (the stated 1σ includes that)")
        else:
            effect = ("such weak hole edges bias the tilt and the distance beyond the stated "
                      "1σ (on ray-traced thin plates a median of 1.3 mm in distance, up to 6 "
                      "mm), and the rim could not stand in for them (that needs image noise "
                      "that shows whether the camera's response is gamma-encoded or linear)")
        notes.append(
            f"image '{name}': the holes' interiors are lit to {ratio:.2f} of the face's grey "
            f"level{found}; {effect}: expected darker bores (a light beside the camera rather "
            f"than at the lens).")
    return notes


def _share(fraction: float) -> str:
    """A share in per cent for a sentence: "< 1 %" below one per cent."""
    return "< 1 %" if fraction < 0.005 else f"{100 * fraction:.0f} %"


def _clipped_summary(obs: FlangeObservation) -> dict:
    """``clipped_edge_fraction`` and ``clipped_kept_fraction`` of :class:`FlangePose`."""
    left_out = sum(c.clipped_left_out for c in obs.contours)
    kept = sum(c.clipped_kept for c in obs.contours)
    total = sum(c.n_points for c in obs.contours) + left_out
    return {"clipped_edge_fraction": (left_out + kept) / total if total else 0.0,
            "clipped_kept_fraction": kept / total if total else 0.0}


def _hole_interior_ratio(gray, camera: CameraModel, flange: FlangeModel, names,
                         flange2cam) -> float:
    """Median grey level inside the holes ``names`` (their centres and half radii) over the
    median level of the face around them (rings at 1.6 radii, within the rim and clear of the
    other holes), at the pose ``flange2cam``; nan when either has no sample."""
    T = np.asarray(flange2cam, dtype=np.float64)
    holes = [(np.asarray(c, dtype=np.float64), r) for n, c, r in flange.circles()
             if n in names and n != "outer"]
    if not holes:
        return float("nan")
    theta = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    ring = np.column_stack([np.cos(theta), np.sin(theta)])
    inside = np.concatenate([c + f * r * ring for c, r in holes for f in (0.0, 0.5)])
    face = np.concatenate([c + 1.6 * r * ring for c, r in holes])
    clear = np.linalg.norm(face, axis=1) < flange.outer_radius - 0.5
    for c, r in holes:
        clear &= np.linalg.norm(face - c, axis=1) > 1.3 * r

    def levels(xy):
        uv = camera.project(transform_points(T, np.column_stack([xy, np.zeros(len(xy))])))
        h, w = gray.shape
        ok = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        return _sample_gray(gray, uv[ok]) if np.any(ok) else np.empty(0)

    lit, level = levels(inside), levels(face[clear])
    if not lit.size or not level.size or np.median(level) <= 0:
        return float("nan")
    return float(np.median(lit) / np.median(level))


def _refit_lit_holes(gray, camera: CameraModel, flange: FlangeModel, names, fit: RefinedPose,
                     ratio: float) -> tuple[RefinedPose, bool]:
    """(``fit``, False), or — where the holes' interiors are lit (``ratio``, from
    :func:`_hole_interior_ratio`, ≥ ``LIT_HOLES_RATIO``) — the same edge points fitted again
    from it with an edge offset of the holes' own, so that their sizes no longer set the
    distance, and whether the common offset was held.

    Freed of the holes' sizes, the common offset would be set by the holes' pattern against
    the rim, whose lit walls bias it (−0.39 against +0.11 px on one noise-free view), and the
    distance follows it.  So it is held — with 1σ :func:`predicted_offset_std_px`, which the
    covariance includes — at the value the rim's blur predicts
    (:func:`predicted_edge_offset_px`) where the image noise shows a gamma-encoded camera, at 0
    where it shows a linear one (:func:`_camera_response`); where it cannot tell, the offset
    stays free.  The refit starts at the checked pose and only moves it locally (branch, spin
    and checks stay those of ``fit``)."""
    if not ratio >= LIT_HOLES_RATIO:  # also nan: no samples to judge by
        return fit, False
    response = _camera_response(gray, camera, flange, names, fit.flange2cam)
    # a linear camera's edges sit where the step is: no gamma, no offset
    predicted = (predicted_edge_offset_px(fit.observation) if response == "gamma"
                 else 0.0 if response == "linear" else math.nan)
    held = math.isfinite(predicted)

    # the holes' own offset replaces the tips' (step 11), which the tight pass may have fitted
    # where its start read the bores just below LIT_HOLES_RATIO
    untipped = _with_tip_offset(fit.observation, 0.0)

    def refit(hold: bool) -> RefinedPose:
        return refine_flange_pose(untipped, fit.flange2cam,
                                  init_edge_offset_px=predicted if hold else fit.edge_offset_px,
                                  fit_edge_offset=not hold,
                                  edge_offset_std_px=(predicted_offset_std_px(flange) if hold
                                                      else 0.0),
                                  max_warmup=0, max_rounds=4,
                                  round_tol_sigma=WARM_ROUND_TOL_SIGMA, hole_edge_offset=True)

    try:
        lit = refit(held)
    except (DegenerateError, np.linalg.LinAlgError):
        if not held:
            return fit, False
        held = False  # the offset free as before, rather than no refit at all
        try:
            lit = refit(False)
        except (DegenerateError, np.linalg.LinAlgError):
            return fit, False
    logger.debug("image '%s': lit holes (interior %.2f of the face): common edge offset %s "
                 "(fitted before: %+.3f px), holes' own %+.3f ± %.3f px, centre moved %.3f mm",
                 fit.observation.image, ratio,
                 f"held at {predicted:+.3f} px ({response} response)" if held else "fitted",
                 fit.edge_offset_px, lit.hole_edge_offset_px, lit.hole_edge_offset_std_px,
                 float(np.linalg.norm(lit.flange2cam[:3, 3] - fit.flange2cam[:3, 3])))
    return lit, held


def _camera_response(gray, camera: CameraModel, flange: FlangeModel, names,
                     flange2cam) -> str | None:
    """``"gamma"`` or ``"linear"``: the camera's response as the image noise shows it, or None
    when it cannot tell.

    The pixel noise on the face against that on the background beside the rim
    (:func:`_region_noise`).  Shot noise grows with the linear signal L as √L and read noise is
    constant, so in a linear camera the noise ratio face/background lies between 1 (read noise
    alone) and √(E_face/E_back) (shot noise alone) on a face brighter than its background.  A
    gamma curve E = L^γ scales the noise by dE/dL ∝ L^(γ−1): between (L_f/L_b)^(γ−1) and
    (L_f/L_b)^(γ−½).  So a ratio below 1 (``GAMMA_NOISE_RATIO_MAX``, with a margin) can only be
    a gamma curve, and one above what the steepest accepted curve (``RESPONSE_GAMMA_MAX``)
    could give at the measured levels, with a margin (``LINEAR_NOISE_MARGIN``), only a linear
    response.  Not judged: a face not clearly brighter than the background
    (``RESPONSE_MIN_CONTRAST``), a face at ``RESPONSE_MAX_LEVEL`` or above (clipped: its noise
    gone), a background at ``RESPONSE_MIN_LEVEL`` or below (clipped at black), and a region
    whose residuals are not white (``NOISE_WHITENESS_MAX``: texture there would pass for
    noise)."""
    face, back = _region_noise(gray, camera, flange, names, flange2cam)
    if face is None or back is None:
        return None
    (sigma_f, level_f, white_f), (sigma_b, level_b, white_b) = face, back
    if not (level_f < RESPONSE_MAX_LEVEL and level_b > RESPONSE_MIN_LEVEL
            and level_f > RESPONSE_MIN_CONTRAST * level_b
            and max(white_f, white_b) < NOISE_WHITENESS_MAX and sigma_b > 0):
        return None
    ratio = sigma_f / sigma_b
    if ratio < GAMMA_NOISE_RATIO_MAX:
        return "gamma"
    g = RESPONSE_GAMMA_MAX
    steepest = ((level_f / level_b) ** (1.0 / g)) ** (g - 0.5)
    if ratio > max(1.0, steepest) * (1.0 + LINEAR_NOISE_MARGIN):
        return "linear"
    return None


def _region_noise(gray, camera: CameraModel, flange: FlangeModel, names, flange2cam):
    """``(face, background)``, each ``(σ, median grey level, whiteness)`` or None (fewer than
    ``NOISE_MIN_PIXELS`` pixels): the pixel noise on the face (clear of the rim and of the
    holes ``names`` by ``NOISE_MARGIN_PX``) and on a band beside the rim outside it
    (``NOISE_MARGIN_PX`` to 3× that; with a side wall, outside the back rim as well).  σ is a 3σ-trimmed standard deviation of each pixel
    against the mean of its 8 neighbours (smooth shading does not enter it); whiteness is the
    same against the 8 pixels 2 px away over that, 1 for white noise and larger where
    structure of about a pixel's scale (texture seen through the lens) is in the region.  At
    most
    ``NOISE_MAX_SAMPLES`` pixels per region are read, so the cost does not grow with the
    flange's size in the image."""
    T = np.asarray(flange2cam, dtype=np.float64)
    g = np.asarray(gray, dtype=np.float64)
    h, w = g.shape
    axes = camera.project(transform_points(T, np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])))
    px_per_mm = 0.5 * float(np.linalg.norm(axes[1] - axes[0]) + np.linalg.norm(axes[2] - axes[0]))
    if not px_per_mm > 0:
        return None, None
    margin = NOISE_MARGIN_PX / px_per_mm
    R = flange.outer_radius
    # a grid of face samples every NOISE_SPACING_PX px, wider on a large face
    radius_px = R * px_per_mm
    spacing_px = max(NOISE_SPACING_PX, radius_px * math.sqrt(math.pi / NOISE_MAX_SAMPLES))
    grid = np.arange(-R, R, spacing_px / px_per_mm)
    X, Y = np.meshgrid(grid, grid)
    xy = np.column_stack([X.ravel(), Y.ravel()])
    on_face = np.hypot(xy[:, 0], xy[:, 1]) < R - margin
    for n, c, r in flange.circles():
        if n != "outer" and n in names:
            on_face &= np.hypot(xy[:, 0] - c[0], xy[:, 1] - c[1]) > r + margin
    n_theta = int(min(max(2 * np.pi * radius_px, 64), NOISE_MAX_SAMPLES / NOISE_MARGIN_PX))
    theta = np.linspace(0.0, 2.0 * np.pi, n_theta, endpoint=False)
    radii = R + margin * np.linspace(1.0, 3.0, max(int(NOISE_MARGIN_PX), 2))
    ring = np.column_stack([np.outer(radii, np.cos(theta)).ravel(),
                            np.outer(radii, np.sin(theta)).ravel()])
    # the band beside the rim, and for a flange with a side wall beside its back rim too,
    # each part kept where its line of sight passes outside the other rim as well: the wall
    # and its silhouette edge stay out of the background's noise
    band = [np.column_stack([ring, np.full(len(ring), 0.0)])]
    if flange.thickness > 0:
        band.append(np.column_stack([ring, np.full(len(ring), -flange.thickness)]))
        normal, origin = T[:3, 2], T[:3, 3]
        kept = []
        for part, other_z in zip(band, (-flange.thickness, 0.0)):
            P = transform_points(T, part)  # camera frame
            # where each line of sight crosses the other rim's plane, in flange coordinates
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = (normal @ origin + other_z) / (P @ normal)
            crossing = (P * scale[:, None] - origin) @ T[:3, :3]
            kept.append(part[np.hypot(crossing[:, 0], crossing[:, 1]) > R + margin])
        band = kept
    band = np.vstack(band)

    def trimmed(v):
        """``v`` less its median, beyond 3 robust σ trimmed (an edge or a speck in the region
        would dominate a plain variance; integer grey levels make a MAD alone coarse)."""
        v = v - np.median(v)
        mad = 1.4826 * float(np.median(np.abs(v)))
        return v[np.abs(v) <= 3.0 * mad] if mad > 0 else v

    def noise(points):  # flange-frame points, (M, 2) on the face's plane or (M, 3)
        if points.shape[1] == 2:
            points = np.column_stack([points, np.zeros(len(points))])
        uv = camera.project(transform_points(T, points))
        ij = np.round(uv[np.all(np.isfinite(uv), axis=1)]).astype(int)
        ij = np.unique(ij[(ij[:, 0] >= 2) & (ij[:, 0] < w - 2) & (ij[:, 1] >= 2)
                          & (ij[:, 1] < h - 2)], axis=0)
        if len(ij) < NOISE_MIN_PIXELS:
            return None
        x, y = ij[:, 0], ij[:, 1]

        def against_ring(step):  # each pixel less the mean of the 8 pixels `step` px around it
            ring = sum(g[y + dy, x + dx] for dy in (-step, 0, step) for dx in (-step, 0, step)
                       if dy or dx)
            return trimmed(g[y, x] - ring / 8.0)

        near, far = against_ring(1), against_ring(2)
        # a ±3σ-trimmed Gaussian's std is 0.9866 of its σ; the residual's noise gain √(1 + 1/8)
        sigma = float(np.std(near)) / (0.9866 * math.sqrt(1.125))
        # both residuals ignore shading that is linear across 5 px; white noise gives both the
        # same variance, structure of about a pixel's scale (blurred texture) raises the wider
        whiteness = float(np.var(far) / np.var(near)) if np.var(near) > 0 else math.inf
        return sigma, float(np.median(g[y, x])), whiteness

    return noise(xy[on_face]), noise(band)


def _check_tie(edge_src, camera, flange, names, tie, image_name: str,
               lit: bool = False, switched: bool = False) -> None:
    """DetectionError when the branch that lost a near tie (``BRANCH_AMBIGUOUS_RATIO``) puts
    the holes where their edges are as well as the kept one does (fewer than
    ``HOLE_MISPLACED_MIN`` misplaced): then nothing in the image tells the two apart.  When
    the holes' check has ``switched`` to the other branch, the holes have settled it.  Where
    the bores are ``lit`` (``LIT_BORES_NOTE_RATIO``) and the branches are near each other
    (< ``CLOSE_BRANCHES_DEG``: a near-frontal view, whose wrong branch moves the holes by
    little) the holes cannot settle a tie at all, whichever branch the checks kept: refused (a
    ray-traced 7° view lit at the lens, bores at 0.93: the per-hole check took the branch
    13.5° off, or kept it, in 3 of 6 noise draws).  At steep views the branches lie ~100°
    apart and the wrong one's holes several px off, lit or not."""
    rival, low, high, apart = tie
    holes_can_tell = not (lit and apart < CLOSE_BRANCHES_DEG)
    if holes_can_tell and (switched or len(_misplaced_holes(
            edge_src, camera, flange, names, rival)) >= HOLE_MISPLACED_MIN):
        return
    holes = ("both put the holes where their edges are" if holes_can_tell else
             "the holes, their bores lit nearly to the face's level, cannot tell them apart")
    raise DetectionError(
        f"image '{image_name}': the two circle-pose solutions, whose normals are {apart:.1f}° "
        f"apart, explain the image's edges equally well (scores {low:.3f} and {high:.3f}) and "
        f"{holes}, so the face's tilt cannot be told; a view tilted further from the line of "
        f"sight tells them apart.")


def _rim_contrast_sigmas(det: Detection, edge_src, camera: CameraModel, flange: FlangeModel,
                        flange2cam) -> float:
    """Median |∇I·n| along the rim that ``flange2cam`` projects (72 samples, the edge filter
    of ``EDGE_FILTER_SIGMA_PX``), in units of the pixel noise's 1σ after that filter (the
    robust noise estimate over the rim's bounding box × the filter's noise gain:
    :func:`~flangecal.vision.detect.edge_strength_sigmas`)."""
    T = np.asarray(flange2cam, dtype=np.float64)
    theta = np.linspace(0.0, 2.0 * np.pi, 73)[:-1]
    R = flange.outer_radius
    P = np.column_stack([R * np.cos(theta), R * np.sin(theta), np.zeros(theta.shape)])
    uv = camera.project(transform_points(T, P))
    tangent = np.roll(uv, -1, axis=0) - np.roll(uv, 1, axis=0)
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    normal /= np.maximum(np.linalg.norm(normal, axis=1), 1e-12)[:, None]
    return edge_strength_sigmas(edge_src, det.gray, uv, normal, EDGE_FILTER_SIGMA_PX)


def _check_rim_visible(det: Detection, edge_src, camera: CameraModel, flange: FlangeModel,
                       flange2cam, image_name: str) -> None:
    """DetectionError when the fitted rim shows no edge (``RIM_MIN_CONTRAST_SIGMAS``)."""
    contrast = _rim_contrast_sigmas(det, edge_src, camera, flange, flange2cam)
    if not contrast >= RIM_MIN_CONTRAST_SIGMAS:
        raise DetectionError(
            f"image '{image_name}': the flange rim is not visible against what lies behind it "
            f"(its edge is {contrast:.1f}× the image noise where the holes put it, expected "
            f"≥ {RIM_MIN_CONTRAST_SIGMAS:g}×: a wrist or wall as bright as the face?), so "
            f"the pose cannot be trusted.")


def _spun(flange2cam, spin_rad: float) -> np.ndarray:
    """``flange2cam`` rotated by ``spin_rad`` about the flange's own z axis (the face normal
    through the centre): the rim's image stays, the holes move along the pitch circle."""
    c, s = np.cos(spin_rad), np.sin(spin_rad)
    rz = np.eye(4)
    rz[:2, :2] = [[c, -s], [s, c]]
    return np.asarray(flange2cam, dtype=np.float64) @ rz


def _hole_rims_px(camera: CameraModel, flange2cam, centres, radii, spins):
    """:func:`~flangecal.vision.rim_first.hole_rims_px` with ``SPIN_SCAN_SAMPLES`` samples per
    hole: image points and inward unit normals, shape (S, H, SPIN_SCAN_SAMPLES, 2)."""
    return hole_rims_px(camera, flange2cam, centres, radii, spins, SPIN_SCAN_SAMPLES)


def _spin_scan(edge_src, camera: CameraModel, flange: FlangeModel, flange2cam, names,
               edge_offset_px: float = 0.0) -> tuple[float, float]:
    """Spin (rad, about the face normal) at which the holes' predicted contours agree best with
    the image's edges, relative to ``flange2cam``, and the holes' image displacement per radian.

    The spin is the one pose parameter only the holes fix: the rim's many points hold the fit
    wherever the holes' few points are.  When the start puts the holes a few px off (the
    paper method's spin, eq. 16, on a noisy pin ellipse), each hole's edge search then finds
    noise or the wrong side of the hole within its narrow window and the fit stays there, with
    a small reported σ.  This search does not depend on any window: for each spin on a grid of
    ±``SPIN_SCAN_DEG`` the mean edge strength (the bright→dark directional derivative, the
    quantity whose maximum the edge search locates) over each hole's projected contour is
    summed over the holes, and the best grid point is refined by a parabola.

    Returns
    -------
    spin_rad : float
        Best spin offset; 0 when fewer than two holes are in ``names``.
    px_per_rad : float
        Largest image speed of a hole centre per radian of spin (px/rad) at ``flange2cam``.
    """
    holes = [(np.asarray(c, dtype=np.float64), r) for name, c, r in flange.circles()
             if name in names and name != "outer"]
    if len(holes) < 2:
        return 0.0, 0.0
    T = np.asarray(flange2cam, dtype=np.float64)
    centres = np.array([c for c, _ in holes])
    h = 1e-3
    probe = np.zeros((2 * len(holes), 3))
    for k, sign in enumerate((1.0, -1.0)):
        cs, sn = np.cos(sign * h), np.sin(sign * h)
        probe[k * len(holes):(k + 1) * len(holes), 0] = cs * centres[:, 0] - sn * centres[:, 1]
        probe[k * len(holes):(k + 1) * len(holes), 1] = sn * centres[:, 0] + cs * centres[:, 1]
    moved = camera.project(transform_points(T, probe))
    speed = np.linalg.norm(moved[:len(holes)] - moved[len(holes):], axis=1) / (2 * h)
    px_per_rad = float(np.max(speed)) if np.all(np.isfinite(speed)) else 0.0
    if px_per_rad <= 0:
        return 0.0, 0.0
    # the range stays below half the smallest angular gap between holes (no alias of one
    # hole onto its neighbour, for any hole pattern; holes at one angle on other radii do not
    # alias)
    angles = np.sort(np.arctan2(centres[:, 1], centres[:, 0]))
    gaps = np.diff(np.append(angles, angles[0] + 2 * np.pi))
    gaps = gaps[gaps > 1e-6]
    half = min(np.radians(SPIN_SCAN_DEG), 0.45 * float(np.min(gaps)) if gaps.size else np.inf)
    n_half = int(min(400, np.ceil(half * px_per_rad / SPIN_SCAN_STEP_PX)))
    spins = np.linspace(-half, half, 2 * n_half + 1)
    # model points (spin, hole, sample) in the flange frame, rotated about z by each spin
    uv, normal = _hole_rims_px(camera, T, centres, [r for _, r in holes], spins)
    # the observed edge sits edge_offset_px towards the dark side (into the hole)
    pts = uv + edge_offset_px * normal
    strength = -directional_derivative(edge_src, pts.reshape(-1, 2), normal.reshape(-1, 2),
                                       EDGE_FILTER_SIGMA_PX).reshape(uv.shape[:3])
    score = strength.mean(axis=2).sum(axis=1)
    best = int(np.argmax(score))
    spin = float(spins[best])
    if 0 < best < len(spins) - 1:
        sm, sc, sp = score[best - 1], score[best], score[best + 1]
        curv = sm - 2 * sc + sp
        if curv < 0:
            spin += float(np.clip(0.5 * (sm - sp) / curv, -1, 1)) * (spins[1] - spins[0])
    return spin, px_per_rad


def _first_pass(gray, edge_src, camera, flange, names, flange2cam, edge_offset_px: float,
                image_name: str, abandon_score: float = math.inf) -> RefinedPose:
    """The first fit from a start pose: edges searched within ``PAPER_WINDOW_PX`` of its
    contours at ``FIRST_PASS_SPACING_PX`` spacing (it only has to reach the tight window and
    tell the branches apart; :func:`_tight_pass` gives the pose).  Raises
    :class:`~flangecal.vision.refine.FitAbandoned` when the warm-up's score exceeds
    ``abandon_score``."""
    return _refine_from(gray, edge_src, camera, flange, names, flange2cam, edge_offset_px,
                        PAPER_WINDOW_PX, image_name, spacing_px=FIRST_PASS_SPACING_PX,
                        abandon_score=abandon_score)


def _tight_pass(gray, edge_src, camera, flange, names, fit: RefinedPose,
                image_name: str) -> RefinedPose:
    """The final fit: edges searched again in a window of ``TIGHT_SIGMAS`` × the first pass's
    σ around its contours (all samples, the wall contour), then its consistency check.  Where
    the bores are lit (``LIT_TIPS_RATIO``) the holes' tips get an edge offset of their own."""
    window = max(TIGHT_MIN_PX, TIGHT_SIGMAS * fit.sigma_px)
    # lit bores whose sizes still set the distance (below LIT_HOLES_RATIO): the holes'
    # edge-on tips get an edge offset of their own (LIT_TIPS_RATIO)
    lit = flange.thickness <= 0 and (
        LIT_TIPS_RATIO <= _hole_interior_ratio(gray, camera, flange, names, fit.flange2cam)
        < LIT_HOLES_RATIO)
    fit = _refine_from(gray, edge_src, camera, flange, names, fit.flange2cam,
                       fit.edge_offset_px, window, image_name, band_margin_px=0.5,
                       warm_start=True, wall_contour=True, fine_filter=True, lit_bores=lit)
    return _check_wall_contour(fit)


def _check_spin(gray, edge_src, camera, flange, names, fit: RefinedPose,
                image_name: str) -> RefinedPose:
    """``fit`` when the holes' edges agree with its spin (:func:`_spin_scan`); otherwise the fit
    again (both passes) from the spin the holes' edges give, kept when the holes then agree with
    it, or else when fewer of its holes are misplaced (:func:`_misplaced_holes`).  Never raises:
    :func:`_check_holes` judges the result."""
    spin, px_per_rad = _spin_scan(edge_src, camera, flange, fit.flange2cam, names,
                                  fit.edge_offset_px)
    if abs(spin) * px_per_rad <= SPIN_RESTART_PX:
        return fit
    logger.debug("image '%s': the holes' edges put the spin %.2f° from the fit's; refitting",
                 image_name, np.degrees(spin))
    try:
        first = _first_pass(gray, edge_src, camera, flange, names, _spun(fit.flange2cam, spin),
                            fit.edge_offset_px, image_name)
        refit = _tight_pass(gray, edge_src, camera, flange, names, first, image_name)
    except DegenerateError:
        return fit
    spin, px_per_rad = _spin_scan(edge_src, camera, flange, refit.flange2cam, names,
                                  refit.edge_offset_px)
    if abs(spin) * px_per_rad <= SPIN_RESTART_PX:
        return refit
    # neither agrees with the scan: keep the one whose holes are nearer their edges (the rim,
    # most of the points, fits both alike, so the fit's own score does not tell)
    misplaced = [len(_misplaced_holes(edge_src, camera, flange, names, f)) for f in (fit, refit)]
    return refit if misplaced[1] < misplaced[0] else fit


def _hole_shifts(edge_src, camera: CameraModel, flange: FlangeModel, flange2cam, names,
                 edge_offset_px: float = 0.0,
                 reach_px: float = HOLE_SHIFT_REACH_PX) -> tuple[list, np.ndarray]:
    """Image shift (px) of each hole's projected contour that agrees best with the image's
    edges, each hole on its own.

    The same correlation as :func:`_spin_scan` (mean bright→dark edge strength over the
    contour, ``SPIN_SCAN_SAMPLES`` samples), over image translations on a grid of
    ``HOLE_SHIFT_STEP_PX`` within ±``reach_px`` on both axes, refined by a parabola per axis.
    A hole farther off than the reach shows as a shift at the grid's edge (``reach_px`` exactly
    in a coordinate; an interior peak stays half a step inside).

    Returns
    -------
    holes : list of str
    shifts : ndarray, shape (H, 2)
    """
    T = np.asarray(flange2cam, dtype=np.float64)
    holes = [(name, np.asarray(c, dtype=np.float64), r) for name, c, r in flange.circles()
             if name in names and name != "outer"]
    if not holes:
        return [], np.zeros((0, 2))
    uv, normal = _hole_rims_px(camera, T, np.array([c for _, c, _ in holes]),
                               [r for _, _, r in holes], np.zeros(1))
    uv, normal = uv[0], normal[0]
    n = int(np.ceil(reach_px / HOLE_SHIFT_STEP_PX))
    grid = HOLE_SHIFT_STEP_PX * np.arange(-n, n + 1)
    dx, dy = np.meshgrid(grid, grid, indexing="ij")
    d = np.stack([dx.ravel(), dy.ravel()], axis=-1)  # (S, 2)
    pts = uv[:, None, :, :] + edge_offset_px * normal[:, None] + d[None, :, None, :]
    nrm = np.broadcast_to(normal[:, None], pts.shape)
    strength = -directional_derivative(edge_src, pts.reshape(-1, 2), nrm.reshape(-1, 2),
                                       EDGE_FILTER_SIGMA_PX).reshape(pts.shape[:3])
    score = strength.mean(axis=2).reshape(len(holes), len(grid), len(grid))
    shifts = np.zeros((len(holes), 2))
    for i in range(len(holes)):
        a, b = np.unravel_index(int(np.argmax(score[i])), score[i].shape)
        shift = [grid[a], grid[b]]
        for axis, (k, line) in enumerate(((a, score[i][:, b]), (b, score[i][a, :]))):
            if 0 < k < len(grid) - 1:
                curv = line[k - 1] - 2 * line[k] + line[k + 1]
                if curv < 0:  # the vertex is within half a step of the best sample
                    shift[axis] += float(np.clip(0.5 * (line[k - 1] - line[k + 1]) / curv,
                                                 -0.5, 0.5)) * HOLE_SHIFT_STEP_PX
        shifts[i] = shift
    return [h[0] for h in holes], shifts


def _misplaced_holes(edge_src, camera, flange, names, fit: RefinedPose,
                     misplaced_px: float = HOLE_MISPLACED_PX) -> list:
    """Names of the holes whose edges are not where ``fit`` puts them (:func:`_hole_shifts`):
    beyond the search's reach, or more than ``misplaced_px`` from the holes' common shift.

    A shift within reach common to all holes is left out (with at least three holes): it is
    what an unmodelled hole-wall crescent or edge-profile asymmetry does to every hole alike at
    a right pose (and what the fit trades against the rim), while a wrong spin moves the holes
    along the pitch circle in different directions and a wrong branch by different amounts.
    When holes at the reach agree with that common shift (a lit far wall whose inner edge is
    stronger than the mouth's pulls every hole by up to the crescent's width), the search is
    repeated within ``HOLE_SHIFT_WIDE_REACH_PX`` and judged there; holes beyond the reach of
    the last search (a pose far off, whose holes all point the same way) always count.
    """
    holes, shifts = _hole_shifts(edge_src, camera, flange, fit.flange2cam, names,
                                 fit.edge_offset_px)
    reach = HOLE_SHIFT_REACH_PX
    beyond = np.max(np.abs(shifts), axis=1) >= reach - 1e-9 if len(holes) else []
    if len(holes) >= 3 and np.any(beyond) and np.all(
            np.linalg.norm(shifts - shifts.mean(axis=0), axis=1) <= HOLE_MISPLACED_PX):
        # holes at the reach that point the way of the rest: a lit inner wall whose far edge
        # is stronger than the mouth's (a crescent several px wide) pulls every hole alike, by
        # up to its width; look farther before judging
        reach = HOLE_SHIFT_WIDE_REACH_PX
        holes, shifts = _hole_shifts(edge_src, camera, flange, fit.flange2cam, names,
                                     fit.edge_offset_px, reach)
        beyond = np.max(np.abs(shifts), axis=1) >= reach - 1e-9
    if len(holes) >= 3:
        shifts = shifts - shifts.mean(axis=0)
    far = (np.linalg.norm(shifts, axis=1) > misplaced_px) | beyond
    return [h for h, f in zip(holes, far) if f]


def _check_lit_holes(edge_src, camera, flange, names, fit: RefinedPose, ratio: float,
                     image_name: str) -> None:
    """_HolesDisagree when the bores are lit (``LIT_BORES_NOTE_RATIO``) and the holes' edges
    do not agree with ``fit`` to ``HOLE_MISPLACED_LIT_PX``."""
    if not ratio >= LIT_BORES_NOTE_RATIO:
        return
    bad = _misplaced_holes(edge_src, camera, flange, names, fit, HOLE_MISPLACED_LIT_PX)
    if len(bad) < HOLE_MISPLACED_MIN:
        return
    raise _HolesDisagree(
        f"image '{image_name}': the holes' interiors are lit to {ratio:.2f} of the face's grey "
        f"level and the fitted pose does not explain them "
        f"({', '.join(bad)} lie more than {HOLE_MISPLACED_LIT_PX:g} px from their edges), so "
        f"its rotation about the face normal cannot be trusted; a light farther from the lens "
        f"leaves the bores darker.")


def _check_holes(gray, edge_src, camera, flange, names, fit: RefinedPose, alternative,
                 image_name: str) -> tuple[RefinedPose, np.ndarray]:
    """``(fit, alternative)`` when the holes' edges are where ``fit`` puts them; otherwise the
    fit from the other circle-pose branch ``alternative`` when its holes agree (then the
    rejected fit's pose becomes the alternative).

    A rim fits both branches and, with a spin error, any spin: only the holes tell.  At least
    ``HOLE_MISPLACED_MIN`` holes off by more than ``HOLE_MISPLACED_PX`` mean a wrong pose.

    Raises
    ------
    DetectionError
        The holes disagree with both branches' fits.
    """
    bad = _misplaced_holes(edge_src, camera, flange, names, fit)
    if len(bad) < HOLE_MISPLACED_MIN:
        return fit, alternative
    logger.debug("image '%s': holes %s are not where the fit puts them; trying the other "
                 "branch", image_name, ", ".join(bad))
    try:
        other = _first_pass(gray, edge_src, camera, flange, names, alternative, 0.0, image_name)
        other = _tight_pass(gray, edge_src, camera, flange, names, other, image_name)
        other = _check_spin(gray, edge_src, camera, flange, names, other, image_name)
        other_bad = _misplaced_holes(edge_src, camera, flange, names, other)
    except (DetectionError, DegenerateError):
        other_bad = bad
    if len(other_bad) < HOLE_MISPLACED_MIN:
        return other, fit.flange2cam
    raise _HolesDisagree(
        f"image '{image_name}': the fitted pose does not explain the bolt holes "
        f"({', '.join(bad)} lie more than {HOLE_MISPLACED_PX:g} px from their edges), so it "
        f"cannot be trusted.")


def _check_wall_contour(fit: RefinedPose) -> RefinedPose:
    """``fit``, or the fit again without the side wall's back-rim contour when that contour
    does not agree with the rest (see ``WALL_MIN_INLIER_SHARE``, ``WALL_CONSISTENCY_SIGMAS``)."""
    obs = fit.observation
    if not any(c.name == WALL_CONTOUR for c in obs.contours):
        return fit
    wall = obs.contour(WALL_CONTOUR)
    res = edge_residuals(fit.flange2cam, FlangeObservation(obs.image, (wall,), obs.sigma_px),
                         fit.edge_offset_px)
    if res.size >= 2 and res.size >= WALL_MIN_INLIER_SHARE * wall.n_points:
        std_err = float(np.std(res)) * np.sqrt(fit.noise_correlation / res.size)
        if abs(float(np.mean(res))) <= (WALL_CONSISTENCY_SIGMAS * std_err
                                        + WALL_CONSISTENCY_FLOOR_PX):
            return fit
    logger.debug("image '%s': side-wall contour inconsistent with the face, dropped", obs.image)
    rest = replace(obs, contours=tuple(c for c in obs.contours if c.name != WALL_CONTOUR),
                   sigma_px=np.nan)
    return refine_flange_pose(rest, fit.flange2cam, init_edge_offset_px=fit.edge_offset_px,
                              max_warmup=0, max_rounds=4, round_tol_sigma=WARM_ROUND_TOL_SIGMA)


def _check_hole_pattern(gray, edge_src, camera, flange, names, fit: RefinedPose,
                        image_name) -> tuple[RefinedPose, float]:
    """``fit``, or the first pass started again from the holes' own pose when that fits better;
    and the ``_fit_score`` of the holes-only fit (NaN when it failed), which the branch choice
    uses: at a wrong branch the holes do not fit (``HOLE_BRANCH_RATIO``).

    Near a frontal view the rim conic's tilt is poorly conditioned (the ellipse's eccentricity
    is second order in the tilt), and a side wall brighter than the face merges with the rim
    into a single edge at the silhouette: the start can be 4–9° off, the wall bands are then
    predicted on the wrong side, and the first pass settles in a self-consistent wrong pose
    that keeps the merged (biased) rim samples.  The holes lie inside the face and are not
    affected by the wall: a fit of the hole edges alone, started from ``fit``, gives a pose
    independent of the rim.  When its normal is more than ``HOLE_CHECK_SIGMAS`` of its own σ
    away from ``fit``'s, the first pass is repeated from it and the better fit (``_fit_score``:
    the merged rim samples of the wrong pose do not fit a circle) is kept.
    """
    hole_fit = _holes_only_fit(gray, edge_src, camera, flange, names, fit, image_name)
    if hole_fit is None:
        return fit, math.nan
    holes_score = _fit_score(hole_fit)
    # the first pass's covariance leaves out the serial correlation of the edge noise
    sigma_deg = HOLE_NOISE_CORRELATION * pose_std_deg_mm(hole_fit.flange2cam,
                                                         hole_fit.cov6)["normal_deg"]
    gap_deg = angle_between_deg(hole_fit.flange2cam[:3, 2], fit.flange2cam[:3, 2])
    if not gap_deg > HOLE_CHECK_SIGMAS * sigma_deg:
        return fit, holes_score
    try:
        other = _first_pass(gray, edge_src, camera, flange, names, hole_fit.flange2cam,
                            hole_fit.edge_offset_px, image_name)
    except DegenerateError:
        return fit, holes_score
    if _fit_score(other) < _fit_score(fit):
        logger.debug("image '%s': start from the hole pattern (normals %.2f° apart, σ %.2f°)",
                     image_name, gap_deg, sigma_deg)
        return other, holes_score
    return fit, holes_score


def _holes_only_fit(gray, edge_src, camera, flange, names, fit: RefinedPose,
                    image_name) -> RefinedPose | None:
    """The first pass over the holes' edges alone from ``fit`` (None when they are too few):
    at a wrong branch the holes do not fit (``HOLE_BRANCH_RATIO``, ``HOLE_CONFLICT_RATIO``)."""
    holes = [n for n in names if n != "outer"]
    try:
        return _first_pass(gray, edge_src, camera, flange, holes, fit.flange2cam,
                           fit.edge_offset_px, image_name)
    except DegenerateError:
        return None


def _holes_only_score(gray, edge_src, camera, flange, names, fit: RefinedPose,
                      image_name) -> float:
    """``_fit_score`` of :func:`_holes_only_fit` (NaN when there is none)."""
    hole_fit = _holes_only_fit(gray, edge_src, camera, flange, names, fit, image_name)
    return math.nan if hole_fit is None else _fit_score(hole_fit)


def _fit_score(fit: RefinedPose) -> float:
    """Lower is better: the inlier σ inflated by the share of rejected points."""
    return fit.sigma_px * fit.n_points / max(fit.n_inliers, 1)


def _with_tip_offset(observation: FlangeObservation, tip_offset_px: float) -> FlangeObservation:
    """``observation`` with every contour's stored tips' offset (``ContourEdges.tip_offset_px``)
    set to ``tip_offset_px``."""
    return replace(observation, contours=tuple(replace(c, tip_offset_px=float(tip_offset_px))
                                               for c in observation.contours))


def _tip_offset_of(observation: FlangeObservation) -> float:
    """The tips' offset stored with ``observation`` (0 where none was fitted)."""
    return next((c.tip_offset_px for c in observation.contours
                 if c.tip is not None and c.tip_offset_px != 0.0), 0.0)


def _cross_score(fit: RefinedPose, rival: RefinedPose) -> float:
    """Lower is better: the mean truncated squared residual of ``fit``'s pose over the edge
    points of both fits' observations (inliers and rejected alike), in units of the smaller of
    the two σ.

    Each branch's searches follow its own predicted contours, so the two fits' own scores
    describe different point sets; on the union of both, the true pose explains the real
    edges that either search found, the wrong one only its own share of them.
    """
    sigma = max(min(fit.sigma_px, rival.sigma_px), 1e-6)
    clip = CROSS_SCORE_CLIP_SIGMAS ** 2
    total, count = 0.0, 0
    # the rival's points under this fit's own model: its tips' offset, not the rival's
    for obs in (fit.observation,
                _with_tip_offset(rival.observation, _tip_offset_of(fit.observation))):
        res = edge_residuals(fit.flange2cam, obs, fit.edge_offset_px, inliers_only=False) / sigma
        res = res[np.isfinite(res)]
        total += float(np.sum(np.minimum(res * res, clip)))
        count += res.size
    return total / max(count, 1)


def _refine_from(gray, edge_src, camera, flange, names, flange2cam, edge_offset_px, window_px,
                 image_name, band_margin_px: float = 1.0, warm_start: bool = False,
                 spacing_px: float = SAMPLE_SPACING_PX, wall_contour: bool = False,
                 abandon_score: float = math.inf, fine_filter: bool = False,
                 lit_bores: bool = False) -> RefinedPose:
    searches = _predicted_searches(camera, flange, flange2cam, names, window_px, edge_offset_px,
                                   band_margin_px, spacing_px, wall_contour, fine_filter,
                                   lit_bores)
    edge_points, edge_sigma = _run_searches(edge_src, searches)
    obs = _observation(camera, gray, searches, edge_points, image_name, edge_sigma)
    # from an already refined pose the residual scale is right at once: no graduated warm-up.
    # The first pass only has to bring the pose into the tight pass's window (which rejects
    # outliers again on all points): one warm-up fit and one rejection round suffice.
    # (The first pass's covariance is not used: its serial-correlation factor is skipped.)
    def fit(tips: bool) -> RefinedPose:
        return refine_flange_pose(obs, flange2cam, init_edge_offset_px=edge_offset_px,
                                  max_warmup=0 if warm_start else FIRST_PASS_WARMUP,
                                  max_rounds=4 if warm_start else FIRST_PASS_ROUNDS,
                                  account_correlation=warm_start,
                                  round_tol_sigma=(WARM_ROUND_TOL_SIGMA if warm_start
                                                   else FIRST_PASS_ROUND_TOL_SIGMA),
                                  abandon_score=abandon_score, tip_edge_offset=tips)

    if not lit_bores:
        return fit(False)
    # lit bores: the tips' own offset, kept only where the image shows one (it costs the
    # holes' sizes their say in the distance: where the tips are not biased, precision for
    # nothing).  A σ of 0: too few tip points, nothing was fitted, this is the plain fit; a
    # singular fit: the tips' points were all rejected.
    try:
        with_tips = fit(True)
    except (DegenerateError, np.linalg.LinAlgError):
        return fit(False)
    if with_tips.tip_edge_offset_std_px == 0.0:
        return with_tips
    tips = [(c.tips, c.inliers) for c in with_tips.observation.contours if c.tip is not None]
    tip_inliers = sum(int(np.count_nonzero(t & i)) for t, i in tips)
    # kept where it explains most tip samples (an offset fitted to the few that survive the
    # rejection is meaningless) and differs from 0 by more than its noise
    if (tip_inliers >= max(MIN_TIP_POINTS, TIP_MIN_INLIER_SHARE
                           * sum(int(np.count_nonzero(t)) for t, _ in tips))
            and abs(with_tips.tip_edge_offset_px)
            > TIP_OFFSET_SIGMAS * with_tips.tip_edge_offset_std_px):
        return with_tips
    # not significant: one offset for all edges, from this fit's pose and inliers (the
    # offset is near 0, so the plain optimum is near: the final weighted fit alone)
    try:
        return refine_flange_pose(_with_tip_offset(with_tips.observation, 0.0),
                                  with_tips.flange2cam,
                                  init_edge_offset_px=with_tips.edge_offset_px, max_warmup=0,
                                  max_rounds=0, account_correlation=warm_start,
                                  round_tol_sigma=WARM_ROUND_TOL_SIGMA)
    except (DegenerateError, np.linalg.LinAlgError):
        return fit(False)
