"""A forward pinhole camera on the ego car of a highway-env road, drawn with OpenCV.

highway-env renders top-down views only; the paper's frames come from a camera behind the windscreen.
This module draws that camera from the simulator's own geometry: the lanes of `road.network` (each
lane's edges and markings sampled along s and projected) and the vehicles of `road.vehicles` as boxes.

Camera model: an ideal pinhole, no distortion, square pixels, the principal point at the centre of a
square image of `image_px` pixels whose horizontal (and so vertical) field of view is `hfov_deg`:

    f = (image_px / 2) / tan(hfov / 2)        c = (image_px - 1) / 2   (OpenCV puts pixel centres on integers)
    u = c + f X / Z                            v = c + f Y / Z

in the camera frame X right, Y down, Z forward (OpenCV's). The camera is `height_m` above the ground,
`forward_m` ahead of the ego's centre, yawed with the ego's heading, pitched down by `pitch_deg`, never
rolled. A point at forward distance a, right offset b from the camera and height z above the ground is

    X = b        Y = (h - z) cos θ - a sin θ        Z = (h - z) sin θ + a cos θ

so the ground at infinity lies on the horizon row v_h = c - f tan θ, above the centre for a downward
pitch. Geometry is clipped to Z > near_m (and to a frustum far wider than the frame, which keeps
vertices small) before it is projected: nothing behind the camera is drawn.

Conventions: highway-env's world is x right, y DOWN, headings measured from +x towards +y. A car with
heading ψ looks along (cos ψ, sin ψ) and has its right on (-sin ψ, cos ψ), which is also the direction
of a lane's positive lateral coordinate: a lane's side 0 (line_types[0]) is its left edge.

Drawn back to front: sky above the horizon and off-road ground below it (flat shades), every lane's
surface, its markings (striped: a 3 m stripe every 4.33 m of s, as highway-env draws them; continuous:
whole), then the other vehicles as boxes, farthest first (painter's order), only their faces that look
towards the camera, fading towards the sky's shade with distance (haze). A lane's samples are computed
once per road network and kept in a weak cache (highway-env builds a network at reset and never edits
it); the frame depends on the inputs only, so the same road and poses give the same bytes (with the
same OpenCV: its antialiased fill, which places edges to within about a pixel, defines them).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, fields
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from karnet_data.errors import ConfigError
from karnet_data.records import ImageArray

Array = npt.NDArray[np.float64]

STRIPE_SPACING_M = 4.33  # highway-env's LaneGraphics: stripes start every 4.33 m of s ...
STRIPE_LENGTH_M = 3.0  # ... and are 3 m long
LANE_SAMPLE_M = 2.0  # stations along a lane: a 2 m chord of a 20 m radius is 2.5 cm off the arc
SUBPIXEL_BITS = 4  # OpenCV's `shift`: vertices at 1/16 px, so slow motion still moves edges
_ONE = float(1 << SUBPIXEL_BITS)
MAX_PX = 2.0**20  # vertices farther off the image are clipped to the frustum's sides ...
FRUSTUM_FRAMES = 32  # ... this many frame widths out (|u|, |v| < 2^17 px): well inside int32 at 1/16 px


@dataclass(frozen=True, kw_only=True)
class FrontCameraConfig:
    """Where the camera sits, what it sees and the grey levels it draws with (defaults: Udacity's centre camera)."""

    image_px: int = 256  # square frames, as real frames are squared
    height_m: float = 1.5
    pitch_deg: float = 3.0  # downward
    hfov_deg: float = 60.0
    forward_m: float = 0.5  # ahead of the ego's centre: behind the windscreen of a 5 m car
    near_m: float = 0.3
    max_distance_m: float = 200.0  # lanes and vehicles farther than this are not drawn
    vehicle_height_m: float = 1.5
    marking_width_m: float = 0.15
    # Grey levels as a dashcam's grayscale shows them: bright sky, verges darker than the asphalt.
    sky_shade: int = 200
    ground_shade: int = 95
    road_shade: int = 125
    marking_shade: int = 230
    vehicle_shade: int = 30  # a vehicle's rear at the camera; it fades to sky_shade at max_distance_m

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            low, high = _RANGES[field.name]
            integral = field.type == "int"
            if (integral and (not isinstance(value, int) or isinstance(value, bool))) or not (
                low <= value <= high
            ):
                kind = "an integer" if integral else "a number"
                raise ConfigError(
                    f"FrontCameraConfig.{field.name} must be {kind} in {low}..{high}, got {value!r}"
                )
        if not abs(self.pitch_deg) < self.hfov_deg / 2:
            raise ConfigError(
                f"FrontCameraConfig.pitch_deg must be within ±hfov_deg/2 = ±{self.hfov_deg / 2} so that "
                f"the horizon is in the frame, got {self.pitch_deg}"
            )
        if not self.near_m < self.max_distance_m:
            raise ConfigError(
                f"FrontCameraConfig.near_m must be below max_distance_m ({self.max_distance_m}), got {self.near_m}"
            )

    @property
    def focal_px(self) -> float:
        return self.image_px / 2 / math.tan(math.radians(self.hfov_deg) / 2)

    @property
    def horizon_row(self) -> float:
        """Image row of the horizon (sub-pixel): where the ground plane at infinity projects."""
        return (self.image_px - 1) / 2 - self.focal_px * math.tan(math.radians(self.pitch_deg))


_SHADE = (0, 255)
_RANGES: dict[str, tuple[float, float]] = {
    "image_px": (16, 4096),
    "height_m": (0.2, 10.0),
    "pitch_deg": (-20.0, 20.0),
    "hfov_deg": (10.0, 150.0),
    "forward_m": (-5.0, 5.0),
    "near_m": (0.01, 10.0),
    "max_distance_m": (10.0, 5000.0),
    "vehicle_height_m": (0.1, 10.0),
    "marking_width_m": (0.01, 1.0),
    "sky_shade": _SHADE,
    "ground_shade": _SHADE,
    "road_shade": _SHADE,
    "marking_shade": _SHADE,
    "vehicle_shade": _SHADE,
}


def render_front(road: Any, ego: Any, config: FrontCameraConfig) -> ImageArray:
    """The ego's forward view of a highway-env `Road` (its network and vehicles): (H, W) uint8 grayscale."""
    camera = _Camera(ego, config)
    side = config.image_px
    image = np.full((side, side), config.ground_shade, np.uint8)
    image[: max(0, math.ceil(config.horizon_row))] = config.sky_shade  # rows whose centre is above it
    geometry = _road_geometry(road.network, config.marking_width_m)
    _fill_strips(image, geometry.surfaces, camera, config.road_shade)
    _fill_strips(image, geometry.lines, camera, config.marking_shade)
    _fill_stripes(image, geometry, camera, config.marking_shade)
    _draw_vehicles(image, road, ego, camera, config)
    return image


# --- the camera -----------------------------------------------------------------------------------


class _Camera:
    """The ego's camera pose and intrinsics: world points to camera coordinates to fixed-point pixels."""

    def __init__(self, ego: Any, config: FrontCameraConfig) -> None:
        heading = float(ego.heading)
        self.forward = np.array([math.cos(heading), math.sin(heading)])
        self.right = np.array([-math.sin(heading), math.cos(heading)])  # y is down: +y is right of +x
        self.origin = np.asarray(ego.position, np.float64) + config.forward_m * self.forward
        self.height_m = config.height_m
        pitch = math.radians(config.pitch_deg)
        self.cos_pitch, self.sin_pitch = math.cos(pitch), math.sin(pitch)
        self.focal_px = config.focal_px
        self.centre_px = (config.image_px - 1) / 2
        self.near_m = config.near_m
        self.max_distance_m = config.max_distance_m
        # The frustum as planes p . n > offset: Z > near, and four sides FRUSTUM_FRAMES frame widths out,
        # far enough to be rarely met, near enough to keep fixed-point vertices well inside int32.
        slope = 2 * FRUSTUM_FRAMES * math.tan(math.radians(config.hfov_deg) / 2)
        self.planes = np.array(
            [(0, 0, 1), (1, 0, slope), (-1, 0, slope), (0, 1, slope), (0, -1, slope)], float
        )
        self.offsets = np.array([config.near_m, 0, 0, 0, 0], float)

    def to_camera(self, xy: Array, z_m: Array | float = 0.0) -> Array:
        """World points (..., 2) at height z_m to camera coordinates (..., 3): X right, Y down, Z forward."""
        delta = xy - self.origin
        ahead = delta @ self.forward
        down = self.height_m - z_m
        y = down * self.cos_pitch - ahead * self.sin_pitch
        z = down * self.sin_pitch + ahead * self.cos_pitch
        return np.stack([delta @ self.right, y, np.broadcast_to(z, y.shape)], axis=-1)

    def pixels(self, points: Array) -> Array:
        """Camera points (..., 3) with Z > 0 to pixel coordinates (..., 2): u right, v down."""
        uv: Array = self.centre_px + self.focal_px * points[..., :2] / points[..., 2:3]
        return uv


def _fixed(uv: Array) -> npt.NDArray[np.int32]:
    """Pixel coordinates to OpenCV's fixed-point vertices."""
    return np.round(uv * _ONE).astype(np.int32)


def _vertices(polygon: Array, camera: _Camera) -> npt.NDArray[np.int32] | None:
    """A (M, 3) polygon clipped to the frustum and projected: fixed-point vertices, None if nothing is left.

    Sutherland-Hodgman, the near plane always; the sides only for the rare polygon with a vertex just
    past the near plane far to a side, which would project beyond MAX_PX. A concave polygon may come
    out as pieces joined by zero-width edges along a plane, which fill nothing: the side planes lie
    far outside the image, and the near one projects far below it.
    """
    polygon = _clip_plane(polygon, camera.planes[0], float(camera.offsets[0]))
    if len(polygon) < 3:
        return None
    uv = camera.pixels(polygon)
    if np.abs(uv).max() > MAX_PX:
        for plane in range(1, len(camera.planes)):
            polygon = _clip_plane(polygon, camera.planes[plane], float(camera.offsets[plane]))
            if len(polygon) < 3:
                return None
        uv = camera.pixels(polygon)
    return _fixed(uv)


def _clip_plane(polygon: Array, normal: Array, offset: float) -> Array:
    """The part of a (M, 3) polygon where p . normal > offset."""
    height = polygon @ normal - offset
    inside = height > 0
    if inside.all():
        return polygon
    if not inside.any():
        return polygon[:0]
    following = np.concatenate([height[1:], height[:1]])
    edges = np.flatnonzero(inside != np.concatenate([inside[1:], inside[:1]]))
    start, end = polygon[edges], polygon[(edges + 1) % len(polygon)]
    t = height[edges] / (height[edges] - following[edges])
    crossings = start + t[:, None] * (end - start)
    # Vertex i keeps its place 2i, the crossing on edge i (from i to i + 1) comes right after it.
    order = np.argsort(np.concatenate([2 * np.flatnonzero(inside), 2 * edges + 1]))
    result: Array = np.concatenate([polygon[inside], crossings])[order]
    return result


# --- the road network -----------------------------------------------------------------------------

CHUNK = 16  # stations (or stripes) per bounding circle: what is out of reach is skipped 16 at a time


@dataclass(frozen=True)
class _Strips:
    """Strips of ground along lanes, one after another: their borders at the same stations, (N, 2) each.

    All of one kind are concatenated so that a frame transforms them in a few array operations;
    `first` marks each strip's first station, where a run of visible stations must break. `bends`
    marks the stations where a border may change direction: every station of a curved lane, none of a
    straight one, whose polygon then keeps only the two ends of a run. OpenCV scan-converts an edge at
    the top of each row, from its upper vertex: each vertex in the frame would put a kink of up to half
    a row's run into a shallow straight line, and the kinks would crawl as the car moves.
    """

    left: Array
    right: Array
    first: npt.NDArray[np.bool_]
    bends: npt.NDArray[np.bool_]
    chunk_centre: Array  # (C, 2) and (C,): a circle around every CHUNK consecutive stations
    chunk_radius: Array
    step_m: float  # the longest step between two stations of a border

    @classmethod
    def of(cls, borders: list[tuple[Array, Array, bool]]) -> _Strips:
        """Strips from their (left, right, straight) borders."""
        if not borders:
            empty, none = np.zeros((0, 2)), np.zeros(0, bool)
            return cls(empty, empty, none, none, empty, np.zeros(0), 0.0)
        left = np.concatenate([b[0] for b in borders])
        right = np.concatenate([b[1] for b in borders])
        first = np.zeros(len(left), bool)
        first[np.cumsum([0] + [len(b[0]) for b in borders[:-1]])] = True
        bends = np.concatenate([np.full(len(b[0]), not b[2]) for b in borders])
        centre, radius = _chunk_circles(np.stack([left, right], axis=1))
        steps = [np.sqrt((np.diff(b[k], axis=0) ** 2).sum(axis=1)).max() for b in borders for k in (0, 1)]
        return cls(left, right, first, bends, centre, radius, float(max(steps)))


def _chunk_circles(points: Array) -> tuple[Array, Array]:
    """Bounding circles (C, 2), (C,) of every CHUNK consecutive items of points (N, K, 2)."""
    count = -(-len(points) // CHUNK)
    padded = np.concatenate([points, np.repeat(points[-1:], count * CHUNK - len(points), axis=0)])
    groups = padded.reshape(count, -1, 2)  # (C, CHUNK * K, 2)
    centre = (groups.max(axis=1) + groups.min(axis=1)) / 2
    radius = np.sqrt(((groups - centre[:, None]) ** 2).sum(axis=-1).max(axis=1))
    return centre, radius


@dataclass(frozen=True)
class _RoadGeometry:
    lanes: tuple[Any, ...]  # the network's lanes it was built from, compared by identity
    marking_width_m: float
    surfaces: _Strips  # one strip per lane
    lines: _Strips  # continuous markings
    stripes: Array  # (M, 4, 2) corners of every stripe of the striped markings
    stripe_edge: npt.NDArray[np.intp]  # (M,) which marked edge each stripe is on
    stripe_centre: Array  # (C, 2), (C,): bounding circles of CHUNK stripes
    stripe_radius: Array


_GEOMETRY: weakref.WeakKeyDictionary[Any, _RoadGeometry] = weakref.WeakKeyDictionary()


def _road_geometry(network: Any, marking_width_m: float) -> _RoadGeometry:
    lanes = tuple(network.lanes_list())
    cached = _GEOMETRY.get(network)
    if (
        cached is not None
        and cached.marking_width_m == marking_width_m
        and len(cached.lanes) == len(lanes)
        and all(a is b for a, b in zip(cached.lanes, lanes, strict=True))
    ):
        return cached
    geometry = _build_geometry(lanes, marking_width_m)
    _GEOMETRY[network] = geometry
    return geometry


def _build_geometry(lanes: tuple[Any, ...], marking_width_m: float) -> _RoadGeometry:
    from highway_env.road.lane import LineType, StraightLane

    surfaces: list[tuple[Array, Array, bool]] = []
    lines: list[tuple[Array, Array, bool]] = []
    stripes: list[Array] = []
    drawn: set[tuple[object, ...]] = set()
    w = marking_width_m / 2
    for lane in lanes:
        length = float(lane.length)
        s = np.linspace(0.0, length, max(2, math.ceil(length / LANE_SAMPLE_M) + 1))
        half = _widths(lane, s) / 2
        straight = type(lane) is StraightLane and bool((half == half[0]).all())
        surfaces.append((_positions(lane, s, -half), _positions(lane, s, half), straight))
        for side, line_type in enumerate(lane.line_types):
            if line_type == LineType.NONE:
                continue
            edge = (2 * side - 1) * half  # side 0 is the left edge: negative lateral
            # Neighbouring lanes often both mark their shared edge; on curves their s differ, and two
            # stripe patterns would overlap out of step. Draw each edge once.
            ends = _positions(lane, s[[0, -1]], edge[[0, -1]])
            key = (line_type == LineType.STRIPED, *_edge_key(ends))
            if key in drawn:
                continue
            drawn.add(key)
            if line_type == LineType.STRIPED:
                stripes.append(_stripes(lane, length, side, marking_width_m))
            else:  # CONTINUOUS and CONTINUOUS_LINE: highway-env draws both as one unbroken line
                lines.append((_positions(lane, s, edge - w), _positions(lane, s, edge + w), straight))
    corners = np.concatenate(stripes) if stripes else np.zeros((0, 4, 2))
    edge_of = np.repeat(np.arange(len(stripes)), [len(q) for q in stripes]).astype(np.intp)
    centre, radius = _chunk_circles(corners) if len(corners) else (np.zeros((0, 2)), np.zeros(0))
    return _RoadGeometry(
        lanes, marking_width_m, _Strips.of(surfaces), _Strips.of(lines), corners, edge_of, centre, radius
    )


def _edge_key(ends: Array) -> tuple[tuple[float, float], ...]:
    """An edge's two end points to a decimetre, either way round: equal for two lanes' shared edge."""
    points = sorted((round(float(x), 1), round(float(y), 1)) for x, y in ends)
    return tuple(points)


def _stripes(lane: Any, length: float, side: int, marking_width_m: float) -> Array:
    """Corners (M, 4, 2) of one side's stripes, at the stations highway-env draws them."""
    starts = np.arange(0.0, length, STRIPE_SPACING_M)
    ends = np.minimum(starts + STRIPE_LENGTH_M, length)
    keep = ends - starts > STRIPE_LENGTH_M / 2  # highway-env drops the stub at a lane's end too
    starts, ends = starts[keep], ends[keep]
    edge_start = (2 * side - 1) * _widths(lane, starts) / 2
    edge_end = (2 * side - 1) * _widths(lane, ends) / 2
    w = marking_width_m / 2
    corners = [
        _positions(lane, starts, edge_start - w),
        _positions(lane, ends, edge_end - w),
        _positions(lane, ends, edge_end + w),
        _positions(lane, starts, edge_start + w),
    ]
    return np.stack(corners, axis=1)


def _positions(lane: Any, s: Array, lateral: Array) -> Array:
    """World points (N, 2) of a lane at stations s and lateral offsets (N,): `lane.position`, vectorised."""
    from highway_env.road.lane import CircularLane, StraightLane

    if type(lane) is StraightLane:  # not SineLane, its subclass
        return np.asarray(
            lane.start + np.outer(s, lane.direction) + np.outer(lateral, lane.direction_lateral)
        )
    if type(lane) is CircularLane:
        phi = lane.direction * s / lane.radius + lane.start_phase
        radius = lane.radius - lateral * lane.direction
        return np.asarray(lane.center + radius[:, None] * np.column_stack([np.cos(phi), np.sin(phi)]))
    points = [lane.position(float(a), float(b)) for a, b in zip(s, lateral, strict=True)]
    return np.asarray(points, np.float64).reshape(len(s), 2)


def _widths(lane: Any, s: Array) -> Array:
    return np.array([float(lane.width_at(float(a))) for a in s], np.float64)


def _in_reach(
    centre: Array, radius: Array, count: int, reach_m: float, camera: _Camera
) -> npt.NDArray[np.intp]:
    """Indices of the count items whose chunk's circle comes within reach_m of the camera."""
    gap = np.sqrt(((centre - camera.origin) ** 2).sum(axis=1)) - radius
    chunks = np.flatnonzero(gap <= reach_m)
    index = (chunks[:, None] * CHUNK + np.arange(CHUNK)).ravel()
    return index[index < count]


def _fill_strips(image: ImageArray, strips: _Strips, camera: _Camera, shade: int) -> None:
    """Fill the strips within reach: one polygon per run of stations in front of the camera."""
    # Chunks a station step beyond the reach too: a visible station's neighbours are then at hand.
    reach_m = camera.max_distance_m + strips.step_m
    index = _in_reach(strips.chunk_centre, strips.chunk_radius, len(strips.left), reach_m, camera)
    if not len(index):
        return
    left_xy, right_xy = strips.left[index], strips.right[index]
    left, right = camera.to_camera(left_xy), camera.to_camera(right_xy)
    in_front = np.maximum(left[:, 2], right[:, 2]) > camera.near_m
    reach_sq = np.minimum(
        ((left_xy - camera.origin) ** 2).sum(axis=1), ((right_xy - camera.origin) ** 2).sum(axis=1)
    )
    visible = in_front & (reach_sq <= camera.max_distance_m**2)
    # A run of stations breaks where a strip starts or the chunks in reach skip some.
    first, bends = strips.first[index], strips.bends[index]
    first[1:] |= np.diff(index) != 1
    # One station more on each side, within the strip: a run's first and last segments cross the near
    # plane or the reach.
    grown = visible.copy()
    grown[1:] |= visible[:-1] & ~first[1:]
    grown[:-1] |= visible[1:] & ~first[1:]
    after_gap = np.concatenate([[True], ~grown[:-1]]) | first
    before_gap = np.concatenate([~grown[1:], [True]]) | np.concatenate([first[1:], [True]])
    starts = np.flatnonzero(grown & after_gap)
    stops = np.flatnonzero(grown & before_gap) + 1
    for start, stop in zip(starts, stops, strict=True):
        if stop - start < 2:
            continue
        corners = start + np.flatnonzero(bends[start:stop])
        kept = np.concatenate([[start], corners[(corners > start) & (corners < stop - 1)], [stop - 1]])
        vertices = _vertices(np.concatenate([left[kept], right[kept[::-1]]]), camera)
        # One call per polygon: fillPoly fills several contours even-odd, and curved lanes' runs overlap.
        if vertices is not None:
            cv2.fillPoly(image, [vertices], shade, cv2.LINE_AA, SUBPIXEL_BITS)


def _fill_stripes(image: ImageArray, geometry: _RoadGeometry, camera: _Camera, shade: int) -> None:
    """Fill the stripes within reach, one fillPoly call per marked edge.

    The stripes of one edge never overlap; those of two lanes that meet can, and fillPoly would cut
    the overlap out (it fills several contours even-odd).
    """
    reach_m = camera.max_distance_m
    index = _in_reach(geometry.stripe_centre, geometry.stripe_radius, len(geometry.stripes), reach_m, camera)
    if not len(index):
        return
    quads = geometry.stripes[index]
    points = camera.to_camera(quads)  # (M, 4, 3)
    in_front = points[..., 2] > camera.near_m
    reach = ((quads[:, 0] - camera.origin) ** 2).sum(axis=1) <= camera.max_distance_m**2
    uv = camera.pixels(np.where(in_front[..., None], points, 1.0))  # no division by Z <= 0
    whole = in_front.all(axis=1) & reach & (np.abs(uv) <= MAX_PX).all(axis=(1, 2))
    fixed = np.zeros(uv.shape, np.int32)
    fixed[whole] = _fixed(uv[whole])
    cut = {k: _vertices(points[k], camera) for k in np.flatnonzero(in_front.any(axis=1) & ~whole & reach)}
    edges = geometry.stripe_edge[index]
    for edge in np.unique(edges[whole | np.isin(np.arange(len(index)), list(cut))]):
        polygons = list(fixed[whole & (edges == edge)])
        polygons += [v for k, v in cut.items() if edges[k] == edge and v is not None]
        if polygons:
            cv2.fillPoly(image, polygons, shade, cv2.LINE_AA, SUBPIXEL_BITS)


# --- vehicles -------------------------------------------------------------------------------------

# A box's corners: 0-3 on the ground, 4-7 on top, each rear-left, rear-right, front-right, front-left.
# Its faces (bottom never seen) as corner cycles, with the unit outward normal in the box's
# (forward, right, up) axes, and how much lighter than its rear each is drawn, so that a box reads as one.
_FACES = np.array([(0, 1, 5, 4), (2, 3, 7, 6), (3, 0, 4, 7), (1, 2, 6, 5), (4, 5, 6, 7)])
_FACE_NORMALS = np.array([(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, 1)], np.float64)
_FACE_LIGHTER = (0, 0, 25, 25, 50)
_CORNER_SIGNS = np.array([(-1, -1), (-1, 1), (1, 1), (1, -1)], np.float64)  # (forward, right) halves


def _draw_vehicles(
    image: ImageArray, road: Any, ego: Any, camera: _Camera, config: FrontCameraConfig
) -> None:
    others = [v for v in road.vehicles if v is not ego]
    if not others:
        return
    centres = np.array([v.position for v in others], np.float64).reshape(-1, 2)
    distance = np.sqrt(((centres - camera.origin) ** 2).sum(axis=1))
    # Painter's order: farthest first, ties in the road's order (a stable sort keeps it deterministic).
    for index in np.argsort(-distance, kind="stable"):
        if distance[index] <= config.max_distance_m:
            _draw_box(image, others[index], float(distance[index]), camera, config)


def _draw_box(
    image: ImageArray, vehicle: Any, distance_m: float, camera: _Camera, config: FrontCameraConfig
) -> None:
    heading = float(vehicle.heading)
    axes = np.array([[math.cos(heading), math.sin(heading)], [-math.sin(heading), math.cos(heading)]])
    halves = np.array([float(vehicle.LENGTH), float(vehicle.WIDTH)]) / 2
    footprint = np.asarray(vehicle.position, np.float64) + (_CORNER_SIGNS * halves) @ axes  # (4, 2)
    height = config.vehicle_height_m
    points = camera.to_camera(np.tile(footprint, (2, 1)), np.repeat([0.0, height], 4))  # (8, 3)
    in_front = points[:, 2] > camera.near_m
    if not in_front.any():
        return  # wholly behind the camera
    # A face is seen when the camera is on its outer side: the eye, in the box's own axes, beyond the
    # face's plane (half a length, half a width or the height from the centre).
    eye = np.array([*((camera.origin - np.asarray(vehicle.position)) @ axes.T), camera.height_m - height / 2])
    extent = np.array([*halves, height / 2])
    seen = _FACE_NORMALS @ eye > np.abs(_FACE_NORMALS) @ extent
    haze = min(distance_m / config.max_distance_m, 1.0)
    for face in np.flatnonzero(seen):
        corners = points[_FACES[face]]
        vertices = _vertices(corners, camera)
        if vertices is None:
            continue
        shade = min(255, config.vehicle_shade + _FACE_LIGHTER[face])
        shade = round(shade + (config.sky_shade - shade) * haze)
        cv2.fillConvexPoly(image, vertices, shade, cv2.LINE_AA, SUBPIXEL_BITS)
