"""Scenario presets, procedural from a seed, in the spirit of the paper's sequences.

* ``urban``: a straight four-lane street canyon with building facades, cross streets at
  intersections, parked cars, traffic in both directions, pedestrians, street lights, trees.
* ``loop``: a campus loop (ellipse, ~480 m) with trees along both sides, low walls, open
  lawns, buildings set back, a car park, pedestrians and oncoming traffic.
* ``rural``: a winding two-lane road over rolling terrain, wire fences, scattered trees and
  tree clumps, sparse farm buildings, utility poles, a few vehicles.
* ``suburb``: detached houses behind front gardens with gaps between them, hedges broken by
  driveways (a car on some), garden trees, cars parked at the kerb, a gently bending road.
* ``parking``: the road is the main aisle of an open car lot: double rows of perpendicular bays
  (a share taken per stretch), lamp posts and trees on the islands, people in the aisles, a low
  wall or a store front at the far edge.
* ``industrial``: large sheds set 15-40 m back behind chain-link fences, shipping containers
  (some stacked), parked trucks and lorries on the road.
* ``open``: an open field or plaza with sparse clutter (lamp posts, bollards, bins, barriers,
  benches, trees, many walking people), buildings only far away.
* ``mixed``: each 200 m stretch draws one of the four layouts above with its own object density,
  setback and road width.

The world spans the road from 100 m behind the start to well beyond the ego's travel (so
oncoming traffic keeps coming), in 200 m stretches each drawn from its own random stream: a longer
run with the same seed has the same world plus more road.
"""
from __future__ import annotations

import numpy as np

from ..errors import RollsError
from .world import (BUILDING, FOLLOW_PATH, LINEAR, PEDESTRIAN, POLE, VEGETATION, VEHICLE, Ground, Path, World,
                    WorldBuilder)

LANE = 3.5
CHUNK = 200.0  # m of road generated from one random stream


def _ground(rng: np.random.Generator, slope: float, amplitude: float, wavelength: tuple[float, float],
            waves: int, reflectivity: float, rcs_db: float) -> Ground:
    ang = rng.uniform(0, 2 * np.pi)
    w = []
    for _ in range(waves):
        k = 2 * np.pi / rng.uniform(*wavelength)
        th = rng.uniform(0, 2 * np.pi)
        w.append((amplitude * rng.uniform(0.5, 1.0) / waves, k * np.cos(th), k * np.sin(th), rng.uniform(0, 2 * np.pi)))
    return Ground(0.0, (slope * np.cos(ang), slope * np.sin(ang)), np.asarray(w, dtype=np.float64).reshape(-1, 4),
                  reflectivity, rcs_db)


def _spaced(rng: np.random.Generator, start: float, stop: float, gap: tuple[float, float]) -> np.ndarray:
    """Positions from ``start`` to ``stop`` with gaps drawn from ``gap`` (m)."""
    n = int((stop - start) / gap[0]) + 2
    pos = start + np.cumsum(rng.uniform(*gap, n))
    return pos[pos < stop]


def _vehicles(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 3]`` half extents of cars (70 %), vans and trucks."""
    kind = rng.choice(3, n, p=[0.7, 0.2, 0.1])
    half = np.array([[2.2, 0.9, 0.72], [2.6, 1.0, 1.05], [4.5, 1.25, 1.6]])[kind]
    return half * rng.uniform(0.93, 1.07, (n, 3))


def _pedestrians(b: WorldBuilder, rng: np.random.Generator, xy: np.ndarray, vel: np.ndarray) -> None:
    n = len(xy)
    b.cylinders(xy, rng.uniform(1.55, 1.9, n), rng.uniform(0.22, 0.3, n), PEDESTRIAN, motion=LINEAR,
                lin_velocity=np.column_stack([vel, np.zeros(n)]))


def _traffic(b: WorldBuilder, rng: np.random.Generator, s_lo: float, s_hi: float, offset: float, speed: tuple,
             density: float, direction: int, moving: bool) -> None:
    s0 = _spaced(rng, s_lo, s_hi, (1.0 / density * 0.5, 1.0 / density * 1.5))
    if not s0.size:
        return
    n = len(s0)
    xy, yaw = b.road.place(s0, np.full(n, offset))
    v = rng.uniform(*speed, n) * direction if moving else np.zeros(n)
    b.boxes(xy, _vehicles(rng, n), yaw + (np.pi if direction < 0 else 0.0), VEHICLE, lift=0.1,
            motion=FOLLOW_PATH if moving else 0, path_s0=s0, path_speed=v, path_offset=offset)


def _stable_spaced(rng: np.random.Generator, start: float, stop: float, gap: tuple[float, float]) -> np.ndarray:
    """Like :func:`_spaced`, drawing gaps in fixed blocks so that a later ``stop`` only appends."""
    out, cur = [], start
    while cur < stop:
        block = cur + np.cumsum(rng.uniform(*gap, 16))
        out.append(block)
        cur = block[-1]
    pos = np.concatenate(out) if out else np.zeros(0)
    return pos[pos < stop]


def _chunks(lo: float, hi: float) -> list[tuple[int, float, float]]:
    """``(index, start, stop)`` of the CHUNK-long pieces of arc length covering ``[lo, hi)``."""
    n = int(np.ceil((hi - lo) / CHUNK))
    return [(c, lo + c * CHUNK, lo + (c + 1) * CHUNK) for c in range(n)]


def _world_end(length: float) -> float:
    """Arc length where an open road's world ends. ``length`` is the ego's longest possible
    travel (max speed x duration, from 200 m); oncoming cars (<= 14 m/s) cover up to 14/12 of
    it in the run; plus the sensor range: oncoming traffic keeps coming until the last frame."""
    return 200.0 + length * (1.0 + 14.0 / 12.0) + 250.0


def _urban(rng: np.random.Generator, chunk_rng, length: float, moving: bool) -> World:
    # the road starts 200 m behind the ego's start: arc length s is x + 200
    s_min, s_max = 200.0 - 100.0, _world_end(length)
    road = Path(np.array([[-200.0, 0.0], [s_max + 200.0, 0.0]]))
    b = WorldBuilder(_ground(rng, rng.uniform(0.0, 0.02), 0.15, (60, 140), 2, 0.12, -24.0), road, -LANE / 2)
    chunks = _chunks(s_min, s_max)
    # every chunk must see all crossings near it, whatever the run length: draw past the last one
    crossings = _stable_spaced(rng, s_min + 70, chunks[-1][2] + 100.0, (70.0, 110.0))

    def clear_of_crossings(s, margin):
        """Arc lengths ``s`` whose objects (half length ``margin``) keep out of the cross streets."""
        if not crossings.size:
            return np.ones(len(s), bool)
        margin = np.broadcast_to(np.asarray(margin, np.float64), s.shape)
        return np.all(np.abs(s[:, None] - crossings[None, :]) > 7.0 + margin[:, None], axis=1)

    for c, lo, hi in chunks:
        rng = chunk_rng(c)  # each stretch of street from its own stream: longer runs only append
        for side in (-1, 1):
            # facades: blocks of buildings with small gaps, broken by cross streets, cut at the chunk end
            lengths = rng.uniform(8, 30, 40)
            gaps = np.where(rng.random(40) < 0.3, rng.uniform(0.5, 4.0, 40), 0.0)
            starts = lo + np.cumsum(lengths + gaps) - lengths
            lengths = np.minimum(lengths, hi - starts)
            keep = lengths > 4.0
            lengths, starts = lengths[keep], starts[keep]
            mid = starts + lengths / 2
            ok = clear_of_crossings(mid, lengths / 2)
            mid, lengths = mid[ok], lengths[ok]
            n = len(mid)
            depth = rng.uniform(8, 20, n)
            setback = rng.uniform(12.5, 14.0, n)
            xy, _ = road.place(mid, side * (setback + depth / 2))
            b.boxes(xy, np.column_stack([lengths / 2, depth / 2, rng.uniform(3, 15, n)]), 0.0, BUILDING, sink=0.5,
                    facade=True)
            # parked cars along the kerb
            s = _spaced(rng, lo, hi, (5.0, 12.0))
            s = s[clear_of_crossings(s, 3.0) & (rng.random(len(s)) < 0.5)]
            xy, _ = road.place(s, np.full(len(s), side * 8.3))
            b.boxes(xy, _vehicles(rng, len(s)), 0.0, VEHICLE, lift=0.1)
            # street lights and a few street trees on the sidewalk
            s = _spaced(rng, lo, hi, (20.0, 30.0))
            s = s[clear_of_crossings(s, 1.0)]
            xy, _ = road.place(s, np.full(len(s), side * 9.6))
            b.cylinders(xy, rng.uniform(6, 9, len(s)), rng.uniform(0.1, 0.15, len(s)), POLE)
            s = _spaced(rng, lo, hi, (12.0, 40.0))
            s = s[clear_of_crossings(s, 3.0)]
            xy, _ = road.place(s, np.full(len(s), side * 11.0))
            b.trees(xy, rng, scale=0.8)
            # pedestrians walking along the sidewalk
            s = _spaced(rng, lo, hi, (6.0, 25.0))
            xy, _ = road.place(s, side * rng.uniform(10.0, 12.0, len(s)))
            vx = rng.choice([-1, 1], len(s)) * rng.uniform(0.9, 1.6, len(s)) * (1.0 if moving else 0.0)
            _pedestrians(b, rng, xy, np.column_stack([vx, np.zeros(len(s))]))
        # cross streets of this chunk: buildings down each side street, parked cars in it
        for x_c in crossings[(crossings >= lo) & (crossings < hi)] - 200.0:
            for side in (-1, 1):
                for lateral in (-1, 1):
                    xy = np.array([[x_c + lateral * (7.0 + 6.0), side * 40.0]])
                    b.boxes(xy, [[5.0, 12.0, rng.uniform(4, 14)]], 0.0, BUILDING, sink=0.5, facade=True)
            s = _spaced(rng, 10.0, 60.0, (8.0, 20.0))
            sign = rng.choice([-1, 1], len(s))
            xy = np.column_stack([np.full(len(s), x_c) + rng.uniform(-4.5, 4.5, len(s)), sign * s])
            b.boxes(xy, _vehicles(rng, len(s)), np.pi / 2, VEHICLE, lift=0.1)
        # traffic: ego lane -1.75 m; same direction in the outer lane, oncoming in both others;
        # in the ego lane only cars faster than the ego, starting ahead of it
        _traffic(b, rng, lo, hi, -1.5 * LANE, (6, 12), 1 / 35, 1, moving)
        _traffic(b, rng, lo, hi, 0.5 * LANE, (6, 13), 1 / 40, -1, moving)
        _traffic(b, rng, lo, hi, 1.5 * LANE, (6, 13), 1 / 50, -1, moving)
        _traffic(b, rng, max(lo, 225.0), hi, -0.5 * LANE, (12.5, 14), 1 / 60, 1, moving)
    return b.build("urban")


def _loop(rng: np.random.Generator, chunk_rng, length: float, moving: bool) -> World:
    a, c = rng.uniform(80, 100), rng.uniform(50, 65)
    th = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    road = Path(np.column_stack([a * np.cos(th), c * np.sin(th)]), closed=True)
    b = WorldBuilder(_ground(rng, 0.0, 0.6, (80, 200), 3, 0.18, -21.0), road, -LANE / 2)
    L = road.length
    # trees on both sides (outside = right of counter-clockwise travel = negative offset)
    for off, gap in ((-7.5, (7, 14)), (6.5, (9, 20))):
        s = _spaced(rng, 0, L, gap)
        xy, _ = road.place(s, off + rng.uniform(-1.0, 1.0, len(s)))
        b.trees(xy, rng)
    # low walls outside the trees, with gaps (campus boundary), and thin garden fences
    s = _spaced(rng, 0, L, (12, 25))
    seg = rng.uniform(6, 12, len(s))
    keep = rng.random(len(s)) < 0.6
    s, seg = s[keep], seg[keep]
    xy, yaw = road.place(s, np.full(len(s), -10.5))
    thin = rng.random(len(s)) < 0.4
    thick = np.where(thin, 0.06, 0.3)
    b.boxes(xy, np.column_stack([seg / 2, thick / 2, rng.uniform(0.35, 0.6, len(s))]), yaw, BUILDING, sink=0.05,
            radar_loss_db=np.where(thin, 3.0, np.inf), lidar_pass=np.where(thin, 0.25, 0.0))
    # buildings set back outside the loop
    s = _spaced(rng, 0, L, (35, 70))
    xy, yaw = road.place(s, -rng.uniform(24, 38, len(s)))
    n = len(s)
    b.boxes(xy, np.column_stack([rng.uniform(8, 18, n), rng.uniform(5, 9, n), rng.uniform(3, 10, n)]), yaw,
            BUILDING, sink=0.5, facade=True)
    # inside: open lawns with scattered trees and walking pedestrians
    r = np.sqrt(rng.uniform(0, 1, 25))
    ang = rng.uniform(0, 2 * np.pi, 25)
    b.trees(np.column_stack([(a - 18) * r * np.cos(ang), (c - 18) * r * np.sin(ang)]), rng)
    n = 30
    s = rng.uniform(0, L, n)
    xy, yaw = road.place(s, rng.choice([-1, 1], n) * rng.uniform(4.5, 5.5, n))
    v = rng.uniform(0.8, 1.5, n) * rng.choice([-1, 1], n) * (1.0 if moving else 0.0)
    _pedestrians(b, rng, xy, np.column_stack([np.cos(yaw) * v, np.sin(yaw) * v]))
    # a car park outside, and street lights
    s_park = rng.uniform(0, L)
    rows = np.arange(12)
    xy, yaw = road.place(s_park + rows * 2.8, np.full(12, -16.0))
    park = rng.random(12) < 0.75
    b.boxes(xy[park], _vehicles(rng, int(park.sum())), yaw[park] + np.pi / 2, VEHICLE, lift=0.1)
    s = _spaced(rng, 0, L, (25, 35))
    xy, _ = road.place(s, np.full(len(s), 4.8))
    b.cylinders(xy, rng.uniform(4, 6, len(s)), 0.1, POLE)
    # oncoming traffic only: on a closed loop, cars in the ego's lane would lap it
    _traffic(b, rng, 0, L, LANE / 2, (6, 11), 1 / 60, -1, moving)
    return b.build("loop")


def _rural(rng: np.random.Generator, chunk_rng, length: float, moving: bool) -> World:
    x = np.arange(-200.0, _world_end(length) + 200.0, 1.0)
    amp, wl = rng.uniform(8, 20), rng.uniform(250, 400)
    road = Path(np.column_stack([x, amp * np.sin(2 * np.pi * x / wl)]))
    b = WorldBuilder(_ground(rng, rng.uniform(0.0, 0.02), 3.0, (90, 220), 3, 0.25, -22.0), road, -LANE / 2)
    # the road starts 200 m behind the ego's start
    for c, lo, hi in _chunks(200.0 - 100.0, _world_end(length)):
        rng = chunk_rng(c)  # each stretch of road from its own stream: longer runs only append
        # wire fences along both sides: thin, LiDAR-porous, radar-penetrable; wooden posts
        for side in (-1, 1):
            s = np.arange(lo, hi, 5.0)
            s = s[rng.random(len(s)) < 0.85]
            xy, yaw = road.place(s + 2.5, np.full(len(s), side * 8.0))
            b.boxes(xy, [2.5, 0.03, 0.6], yaw, BUILDING, sink=0.0, lidar_pass=0.6, radar_loss_db=2.0, rcs_db=-15.0)
            xy, _ = road.place(s, np.full(len(s), side * 8.0))
            b.cylinders(xy, 1.3, 0.06, POLE)
        # scattered trees and clumps in the fields
        n = int(CHUNK / 8)
        s = rng.uniform(lo, hi, n)
        off = rng.choice([-1, 1], n) * rng.uniform(11, 70, n)
        xy, _ = road.place(s, off)
        clump = rng.random(n) < 0.3
        extra = xy[clump].repeat(4, axis=0) + rng.normal(0, 4, (4 * int(clump.sum()), 2))
        b.trees(np.vstack([xy, extra]), rng, scale=1.1)
        # sparse farm buildings
        s = _spaced(rng, lo, hi, (80, 200))
        xy, yaw = road.place(s, rng.choice([-1, 1], len(s)) * rng.uniform(20, 50, len(s)))
        m = len(s)
        b.boxes(xy, np.column_stack([rng.uniform(5, 12, m), rng.uniform(4, 8, m), rng.uniform(2.5, 6, m)]),
                yaw + rng.uniform(-0.3, 0.3, m), BUILDING, sink=0.5, facade=True)
        # utility poles on one side, every 40 m
        s = np.arange(lo, hi, 40.0) + rng.uniform(0, 40)
        xy, _ = road.place(s, np.full(len(s), 10.5))
        b.cylinders(xy, rng.uniform(8, 10, len(s)), 0.14, POLE)
        # a few vehicles: oncoming, ahead (faster than the ego), parked at field gates; few walkers
        _traffic(b, rng, lo, hi, LANE / 2, (8, 14), 1 / 120, -1, moving)
        _traffic(b, rng, max(lo, 240.0), hi, -LANE / 2, (12.5, 14), 1 / 200, 1, moving)
        s = _spaced(rng, lo, hi, (60, 150))
        xy, yaw = road.place(s, rng.choice([-1, 1], len(s)) * 10.0)
        b.boxes(xy, _vehicles(rng, len(s)), yaw, VEHICLE, lift=0.1)
        s = _spaced(rng, lo, hi, (60, 160))
        xy, yaw = road.place(s, np.full(len(s), 6.2))
        v = rng.uniform(0.8, 1.4, len(s)) * (1.0 if moving else 0.0)
        _pedestrians(b, rng, xy, np.column_stack([np.cos(yaw) * v, np.sin(yaw) * v]))
    return b.build("rural")


# ---- layouts of the varied worlds: one CHUNK-long stretch each, both sides of the road ----------
# ``p``: "density" (x object counts and chances), "setback" (x distances from the road),
# "kerb" (m from the centreline to the kerbside objects): fixed per scenario, drawn per chunk by ``mixed``


def _trucks(rng: np.random.Generator, n: int) -> np.ndarray:
    """``[n, 3]`` half extents of lorries and articulated trucks."""
    return np.column_stack([rng.uniform(3.5, 8.0, n), rng.uniform(1.2, 1.3, n), rng.uniform(1.5, 1.9, n)])


def _walkers(b: WorldBuilder, rng: np.random.Generator, xy: np.ndarray, moving: bool, speed=(0.7, 1.6)) -> None:
    """Pedestrians at ``xy [N, 2]`` walking in random directions (standing still when not ``moving``)."""
    n = len(xy)
    head = rng.uniform(0, 2 * np.pi, n)
    v = rng.uniform(*speed, n) * (1.0 if moving else 0.0)
    _pedestrians(b, rng, xy, np.column_stack([np.cos(head) * v, np.sin(head) * v]))


def _two_way_traffic(b: WorldBuilder, rng: np.random.Generator, lo: float, hi: float, density: float,
                     moving: bool) -> None:
    """Oncoming cars in the left lane; cars faster than the ego ahead of it in its own lane."""
    _traffic(b, rng, lo, hi, LANE / 2, (6, 13), density / 60, -1, moving)
    _traffic(b, rng, max(lo, 225.0), hi, -LANE / 2, (12.5, 14), density / 120, 1, moving)


def _suburb_chunk(b: WorldBuilder, rng: np.random.Generator, lo: float, hi: float, p: dict, moving: bool) -> None:
    road, dens, back, kerb = b.road, p["density"], p["setback"], p["kerb"]
    for side in (-1, 1):
        # plots of 14-26 m: a detached house set back behind a front garden, gaps between houses
        lot = rng.uniform(14, 26, 20)
        start = lo + np.cumsum(lot) - lot
        keep = (start + lot <= hi) & (rng.random(20) < min(0.9 * dens, 1.0))
        start, lot = start[keep], lot[keep]
        n = len(lot)
        width = lot * rng.uniform(0.45, 0.7, n)
        depth = rng.uniform(8, 12, n)
        off = kerb + back * rng.uniform(6, 12, n) + depth / 2
        xy, yaw = road.place(start + lot / 2, side * off)
        b.boxes(xy, np.column_stack([width / 2, depth / 2, rng.uniform(2.8, 4.5, n)]), yaw, BUILDING, sink=0.3,
                facade=True)
        # hedges along the plot front, broken by a 3-4 m driveway (radar-penetrable, LiDAR-porous)
        gate = rng.uniform(3, 4, n)
        hedge = lot - gate - 1.0
        hx, hyaw = road.place(start + 0.5 + hedge / 2, np.full(n, side * (kerb + 1.5)))
        tall = rng.uniform(0.4, 0.9, n)
        has = rng.random(n) < 0.7
        b.boxes(hx[has], np.column_stack([hedge / 2, rng.uniform(0.3, 0.5, n), tall])[has], hyaw[has], VEGETATION,
                lidar_pass=0.3, radar_loss_db=4.0)
        # a car on the driveway, nose to the house
        car = rng.random(n) < 0.55
        dx, dyaw = road.place(start + lot - 0.5 - gate / 2, side * (kerb + 1.5 + back * rng.uniform(3.0, 5.0, n)))
        b.boxes(dx[car], _vehicles(rng, int(car.sum())), dyaw[car] + np.pi / 2, VEHICLE, lift=0.1)
        # garden trees, parked cars at the kerb, street lights
        m = rng.poisson(6 * dens)
        xy, _ = road.place(rng.uniform(lo, hi, m), side * (kerb + back * rng.uniform(3, 25, m)))
        b.trees(xy, rng, scale=rng.uniform(0.6, 1.0))
        s = _spaced(rng, lo, hi, (6.0, 14.0))
        s = s[rng.random(len(s)) < 0.3 * dens]
        xy, yaw = road.place(s, np.full(len(s), side * (kerb - 1.1)))
        b.boxes(xy, _vehicles(rng, len(s)), yaw, VEHICLE, lift=0.1)
        s = _spaced(rng, lo, hi, (28.0, 40.0))
        xy, _ = road.place(s, np.full(len(s), side * (kerb + 0.4)))
        b.cylinders(xy, rng.uniform(5, 7, len(s)), 0.1, POLE)
        s = _spaced(rng, lo, hi, (15.0, 60.0))
        xy, _ = road.place(s, side * (kerb + rng.uniform(0.3, 1.2, len(s))))
        _walkers(b, rng, xy, moving, (0.8, 1.4))
    _two_way_traffic(b, rng, lo, hi, dens, moving)


def _parking_chunk(b: WorldBuilder, rng: np.random.Generator, lo: float, hi: float, p: dict, moving: bool) -> None:
    road, dens, back, kerb = b.road, p["density"], p["setback"], p["kerb"]
    fill = np.clip(rng.uniform(0.3, 0.9) * dens, 0.05, 0.95)  # share of the bays taken
    for side in (-1, 1):
        # double rows of perpendicular bays (2.6 m wide, 5 m deep) behind aisles of 6.5 m
        rows = int(rng.integers(2, 6))
        for r in range(rows):
            pair_centre = kerb + 5.0 + r * (2 * 5.0 + 6.5) * back
            s = np.arange(lo + rng.uniform(0, 2.6), hi, 2.6)
            for half_row in (-1, 1):
                take = rng.random(len(s)) < fill
                xy, yaw = road.place(s[take], np.full(int(take.sum()), side * (pair_centre + half_row * 2.5)))
                b.boxes(xy, _vehicles(rng, int(take.sum())), yaw + np.pi / 2 + rng.normal(0, 0.04, len(xy)),
                        VEHICLE, lift=0.1)
            # lamp posts on the island between the two rows, and a tree now and then
            s = _spaced(rng, lo, hi, (25.0, 40.0))
            xy, _ = road.place(s, np.full(len(s), side * pair_centre))
            b.cylinders(xy, rng.uniform(8, 10, len(s)), 0.13, POLE)
            m = rng.poisson(2 * dens)
            xy, _ = road.place(rng.uniform(lo, hi, m), np.full(m, side * pair_centre))
            b.trees(xy, rng, scale=0.8)
            # people walking down the aisles to and from their cars
            m = rng.poisson(3 * dens)
            xy, _ = road.place(rng.uniform(lo, hi, m), side * (pair_centre - 5.0 - 3.25 * back + rng.normal(0, 1, m)))
            _walkers(b, rng, xy, moving, (0.6, 1.4))
        # the lot's edge: a low wall, sometimes a store front
        edge = kerb + 5.0 + rows * (2 * 5.0 + 6.5) * back + 2.0
        if rng.random() < 0.6:
            xy, yaw = road.place(np.array([(lo + hi) / 2]), np.array([side * edge]))
            b.boxes(xy, [[CHUNK / 2 * rng.uniform(0.5, 1.0), 0.15, rng.uniform(0.4, 1.0)]], yaw, BUILDING, sink=0.05)
        if rng.random() < 0.4:
            w = rng.uniform(20, 60)
            xy, yaw = road.place(np.array([rng.uniform(lo + w / 2, hi - w / 2)]), np.array([side * (edge + 12)]))
            b.boxes(xy, [[w / 2, 10.0, rng.uniform(4, 8)]], yaw, BUILDING, sink=0.3, facade=True)
    # cars driving down the main aisle both ways, slowly
    _traffic(b, rng, lo, hi, LANE / 2, (3, 7), dens / 50, -1, moving)
    _traffic(b, rng, max(lo, 225.0), hi, -LANE / 2, (12.5, 14), dens / 150, 1, moving)


def _industrial_chunk(b: WorldBuilder, rng: np.random.Generator, lo: float, hi: float, p: dict,
                      moving: bool) -> None:
    road, dens, back, kerb = b.road, p["density"], p["setback"], p["kerb"]
    for side in (-1, 1):
        fence = kerb + rng.uniform(1.5, 3.5)
        # chain-link fence along the plots (LiDAR-porous, radar-penetrable, weak), gaps for the gates
        s = np.arange(lo, hi, 5.0)
        s = s[rng.random(len(s)) < 0.85]
        xy, yaw = road.place(s + 2.5, np.full(len(s), side * fence))
        b.boxes(xy, [2.5, 0.03, 1.0], yaw, BUILDING, lidar_pass=0.6, radar_loss_db=2.0, rcs_db=-15.0)
        xy, _ = road.place(s, np.full(len(s), side * fence))
        b.cylinders(xy, 2.0, 0.05, POLE)
        # large sheds set far back
        length = rng.uniform(30, 80, 6)
        start = lo + np.cumsum(length + rng.uniform(8, 30, 6)) - length
        keep = start + length <= hi + 20.0
        start, length = start[keep], length[keep]
        n = len(start)
        depth = rng.uniform(20, 45, n)
        xy, yaw = road.place(start + length / 2, side * (fence + back * rng.uniform(15, 40, n) + depth / 2))
        b.boxes(xy, np.column_stack([length / 2, depth / 2, rng.uniform(3.5, 6.5, n)]), yaw, BUILDING, sink=0.3,
                facade=True)
        # shipping containers (20 / 40 ft, metal), some stacked two high, in the yards
        m = rng.poisson(10 * dens)
        xy, yaw = road.place(rng.uniform(lo, hi, m), side * (fence + back * rng.uniform(3, 14, m)))
        yaw = yaw + rng.choice([0.0, np.pi / 2], m)
        half = np.column_stack([np.where(rng.random(m) < 0.5, 3.05, 6.1), np.full(m, 1.22), np.full(m, 1.3)])
        b.boxes(xy, half, yaw, BUILDING, rcs_db=-3.0)
        two = rng.random(m) < 0.35
        b.boxes(xy[two], half[two], yaw[two], BUILDING, lift=2.6, rcs_db=-3.0)
        # trucks parked in the yards and at the kerb
        m = rng.poisson(3 * dens)
        xy, yaw = road.place(rng.uniform(lo, hi, m), side * (fence + back * rng.uniform(4, 12, m)))
        b.boxes(xy, _trucks(rng, m), yaw + rng.choice([0.0, np.pi / 2], m), VEHICLE, lift=0.3)
        s = _spaced(rng, lo, hi, (20.0, 60.0))
        xy, yaw = road.place(s, np.full(len(s), side * (kerb - 1.4)))
        b.boxes(xy, _trucks(rng, len(s)), yaw, VEHICLE, lift=0.3)
        s = _spaced(rng, lo, hi, (35.0, 50.0))
        xy, _ = road.place(s, np.full(len(s), side * (kerb + 0.5)))
        b.cylinders(xy, rng.uniform(8, 11, len(s)), 0.14, POLE)
        m = rng.poisson(2 * dens)
        xy, _ = road.place(rng.uniform(lo, hi, m), side * (fence + rng.uniform(1, 10, m)))
        _walkers(b, rng, xy, moving)
    # lorries and vans on the road
    s0 = _spaced(rng, lo, hi, (60.0 / dens, 180.0 / dens))
    xy, yaw = road.place(s0, np.full(len(s0), LANE / 2))
    v = rng.uniform(6, 11, len(s0)) * -1 * (1.0 if moving else 0.0)
    b.boxes(xy, _trucks(rng, len(s0)), yaw + np.pi, VEHICLE, lift=0.3, motion=FOLLOW_PATH if moving else 0,
            path_s0=s0, path_speed=v, path_offset=LANE / 2)
    _two_way_traffic(b, rng, lo, hi, 0.6 * dens, moving)


def _open_chunk(b: WorldBuilder, rng: np.random.Generator, lo: float, hi: float, p: dict, moving: bool) -> None:
    road, dens, back, kerb = b.road, p["density"], p["setback"], p["kerb"]
    for side in (-1, 1):
        def scatter(count, near=0.0, far=70.0):
            """``count`` random spots on this side, ``near``-``far`` m beyond the kerb."""
            m = rng.poisson(count * dens)
            return road.place(rng.uniform(lo, hi, m), side * (kerb + near + back * rng.uniform(0, far - near, m)))

        xy, _ = scatter(8, 0.5, 60)  # lamp posts, sign posts
        b.cylinders(xy, rng.uniform(2.5, 9, len(xy)), rng.uniform(0.05, 0.14, len(xy)), POLE)
        xy, _ = scatter(10, 0.5, 40)  # bollards
        b.cylinders(xy, rng.uniform(0.8, 1.1, len(xy)), 0.1, POLE)
        xy, _ = scatter(5, 0.5, 50)  # bins
        b.cylinders(xy, rng.uniform(0.9, 1.2, len(xy)), rng.uniform(0.25, 0.4, len(xy)), BUILDING)
        xy, yaw = scatter(5, 1.0, 50)  # concrete barriers and benches
        m = len(xy)
        bench = rng.random(m) < 0.4
        half = np.where(bench[:, None], [0.9, 0.3, 0.23], [1.0, 0.3, 0.4]) * rng.uniform(0.9, 1.3, (m, 1))
        b.boxes(xy, half, yaw + rng.uniform(-0.5, 0.5, m), BUILDING)
        xy, _ = scatter(7, 2.0, 80)  # trees
        b.trees(xy, rng, scale=rng.uniform(0.7, 1.2))
        xy, _ = scatter(12, 0.5, 60)  # people crossing the open space
        _walkers(b, rng, xy, moving)
        xy, yaw = scatter(1.5, 3.0, 50)  # a car parked on the square now and then
        b.boxes(xy, _vehicles(rng, len(xy)), yaw + rng.uniform(0, np.pi, len(xy)), VEHICLE, lift=0.1)
        if rng.random() < 0.5:  # buildings far away at the edge of the open area
            m = int(rng.integers(1, 4))
            xy, yaw = road.place(rng.uniform(lo, hi, m), side * (kerb + back * rng.uniform(60, 90, m)))
            b.boxes(xy, np.column_stack([rng.uniform(8, 25, m), rng.uniform(6, 12, m), rng.uniform(4, 15, m)]), yaw,
                    BUILDING, sink=0.3, facade=True)
    _two_way_traffic(b, rng, lo, hi, 0.5 * dens, moving)


LAYOUTS = {"suburb": _suburb_chunk, "parking": _parking_chunk, "industrial": _industrial_chunk, "open": _open_chunk}
# per layout: (kerb offset m, ground sigma0 dB, ground albedo)
_LAYOUT_GROUND = {"suburb": (7.5, -23.0, 0.14), "parking": (3.8, -24.0, 0.11), "industrial": (8.0, -24.0, 0.12),
                  "open": (5.5, -22.0, 0.16)}


def _varied_road(rng: np.random.Generator, length: float, amplitude: float) -> Path:
    """An open road from 200 m behind the start along x, bending by up to ``amplitude`` m."""
    x = np.arange(-200.0, _world_end(length) + 200.0, 1.0)
    amp, wl = rng.uniform(0, amplitude), rng.uniform(250, 500)
    return Path(np.column_stack([x, amp * np.sin(2 * np.pi * x / wl)]))


def _layout_world(layout: str | None, bend: float):
    """A builder for one layout on every chunk (``layout`` None: ``mixed``, each chunk draws a
    layout, a density, a setback and a road width of its own)."""
    def build(rng: np.random.Generator, chunk_rng, length: float, moving: bool) -> World:
        kerb, rcs, albedo = _LAYOUT_GROUND[layout or "open"]
        road = _varied_road(rng, length, bend)
        b = WorldBuilder(_ground(rng, rng.uniform(0.0, 0.02), 0.15, (60, 140), 2, albedo, rcs), road, -LANE / 2)
        for c, lo, hi in _chunks(200.0 - 100.0, _world_end(length)):
            crng = chunk_rng(c)  # each stretch of road from its own stream: longer runs only append
            if layout is None:
                name = str(crng.choice(list(LAYOUTS)))
                p = {"density": crng.uniform(0.4, 1.6), "setback": crng.uniform(0.7, 1.5),
                     "kerb": _LAYOUT_GROUND[name][0] * crng.uniform(0.8, 1.3)}
            else:
                name, p = layout, {"density": 1.0, "setback": 1.0, "kerb": kerb}
            LAYOUTS[name](b, crng, lo, hi, p, moving)
        return b.build(layout or "mixed")

    return build


# ego start arc length along the road per scenario
EGO_START = {"urban": 200.0, "loop": 0.0, "rural": 200.0, "suburb": 200.0, "parking": 200.0, "industrial": 200.0,
             "open": 200.0, "mixed": 200.0}
BUILDERS = {"urban": _urban, "loop": _loop, "rural": _rural, "suburb": _layout_world("suburb", 15.0),
            "parking": _layout_world("parking", 0.0), "industrial": _layout_world("industrial", 5.0),
            "open": _layout_world("open", 20.0), "mixed": _layout_world(None, 15.0)}


def make_world(scenario: str, seed: int, length: float, moving_objects: bool = True) -> World:
    """The world of ``scenario`` for ``seed``, long enough for ``length`` m of ego travel.

    Along-road content comes in CHUNK-long stretches, each from its own random stream, so a
    longer run sees the same world as a shorter one with the same seed, plus more road.
    """
    if scenario not in BUILDERS:
        raise RollsError(f"scenario must be one of {sorted(BUILDERS)}, got {scenario!r}")
    key = [seed, 1, list(BUILDERS).index(scenario)]
    rng = np.random.default_rng(np.random.SeedSequence(key))

    def chunk_rng(c: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(key + [2, c]))

    return BUILDERS[scenario](rng, chunk_rng, float(length), moving_objects)
