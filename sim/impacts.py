"""Particle-solid impacts (Howes & Forrest): reflection about a randomly perturbed normal,
damping by incidence angle, Coulomb friction, sliding, splitting in two, absorption.

A drop meeting a solid faster than its material's ``slide_speed`` along the normal *impacts*:
its velocity is split about the surface normal tilted at random by ``roughness``; the normal
part is reversed and scaled by the restitution e(theta) of the incidence angle theta (near 1 at
grazing, near 0 head-on), and the tangential part loses at most ``friction`` times the normal
impulse (1 + e) v_n (Coulomb). Above ``split_speed`` a drop larger than ``split_min_radius``
splits into two halves. A slower contact is *sliding*: the normal velocity is removed and
friction acts on the tangential velocity with the removed normal speed as the impulse.
An absorbing solid (a pool) takes the drop (:mod:`sim.absorption`).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from sim import absorption, events, vec
from sim.events import ImpactEvents, ImpactOutcome, SplitEvents
from sim.paths import Paths
from sim.solids import CONTACT_GAP
from sim.spec import MaterialSpec, RestitutionLaw
from sim.state import Particles, ParticleState, State
from sim.streams import Keyed, purpose

IMPACTS = events.count("impacts", "water drops striking a solid (sliding contacts are not impacts)")
IMPACTS_SPLIT = events.count("impacts_split", "impacts that split the drop in two")
IMPACTS_ABSORBED = events.count("impacts_absorbed", "impacts on absorbing solids (the drop is taken)")
SPLITS = events.count("splits", "drops split in two on impact")
OVERFLOW_SPLIT = events.count(
    "overflow_split", "splits the water capacity refused (the drop reflected whole)", "overflow"
)

#: A tilted normal must keep this cosine with the true one, else the true normal is used.
SMALLEST_TILT_COSINE = 0.2


@dataclass(frozen=True)
class Materials:
    """Per-solid material arrays (S,), named as the :class:`sim.spec.MaterialSpec` keys."""

    restitution: tuple[RestitutionLaw, ...]
    restitution_grazing: np.ndarray
    restitution_head_on: np.ndarray
    restitution_value: np.ndarray
    roughness: np.ndarray
    friction: np.ndarray
    split_speed: np.ndarray
    split_min_radius: np.ndarray
    split_spread: np.ndarray
    absorb: np.ndarray
    slide_speed: np.ndarray

    @functools.cached_property
    def laws(self) -> dict[RestitutionLaw, np.ndarray]:
        """(S,) bool per law: which solids use it."""
        return {law: np.array([used is law for used in self.restitution], dtype=bool) for law in RestitutionLaw}


def compile_materials(specs: list[MaterialSpec]) -> Materials:
    """Materials of each solid, in solid order."""
    column = lambda name: np.array([getattr(m, name) for m in specs], dtype=float)  # noqa: E731
    return Materials(
        restitution=tuple(m.restitution for m in specs),
        restitution_grazing=column("restitution_grazing"),
        restitution_head_on=column("restitution_head_on"),
        restitution_value=column("restitution_value"),
        roughness=column("roughness"),
        friction=column("friction"),
        split_speed=column("split_speed"),
        split_min_radius=column("split_min_radius"),
        split_spread=column("split_spread"),
        absorb=np.array([m.absorb for m in specs], dtype=bool),
        slide_speed=column("slide_speed"),
    )


def restitution(angle: np.ndarray, solid: np.ndarray, materials: Materials) -> np.ndarray:
    """(K,) normal restitution at incidence ``angle`` (K,) rad from the surface on ``solid`` (K,)."""
    laws = materials.laws
    smooth = (
        materials.restitution_head_on[solid]
        + (materials.restitution_grazing[solid] - materials.restitution_head_on[solid]) * np.cos(angle) ** 2
    )
    bai_gosman = np.clip(0.993 - 1.76 * angle + 1.56 * angle**2 - 0.49 * angle**3, 0.0, 1.0)
    return np.select(
        [laws[RestitutionLaw.SMOOTH][solid], laws[RestitutionLaw.BAI_GOSMAN][solid]],
        [smooth, bai_gosman],
        materials.restitution_value[solid],
    )


def perturbed_normals(normal: np.ndarray, roughness: np.ndarray, velocity: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """(K, 3) unit normals tilted at random by ``roughness`` (K,): normal + roughness ``noise``
    ((K, 3) standard normal), made a unit vector; a tilt that would turn the normal more than
    ~78 degrees from the true one, or face it along the incoming velocity (so that the drop
    would not be reflected at all), keeps the true normal."""
    tilted = vec.unit(normal + noise * roughness[:, None])
    keep = (vec.dot(tilted, normal) < SMALLEST_TILT_COSINE) | (vec.dot(tilted, velocity) >= 0)
    return np.where(keep[:, None], normal, tilted)


def coulomb(tangential: np.ndarray, impulse: np.ndarray, friction: np.ndarray) -> np.ndarray:
    """(K, 3) tangential velocities after a tangential impulse of at most ``friction`` x
    ``impulse`` (K,) m/s against them (it stops them, never reverses them)."""
    speed = vec.norm(tangential)
    kept = 1.0 - np.minimum(friction * impulse, speed) / np.maximum(speed, 1e-300)
    return tangential * kept[:, None]


def reflect(velocity: np.ndarray, normal: np.ndarray, solid: np.ndarray, materials: Materials, noise: np.ndarray):
    """Rebound velocities (K, 3) about normals perturbed by ``noise`` (see
    :func:`perturbed_normals`), and the incidence angles (K,).

    About the tilted normal n': v_n = v.n' n', v_t = v - v_n; v_out = coulomb(v_t, (1 + e)|v.n'|)
    - e v_n with e = e(theta), theta the incidence angle on the true surface; any part still
    heading into the true surface is removed. |v_out| <= |v| always.
    """
    speed = vec.norm(velocity)
    into = -vec.dot(velocity, normal)
    angle = np.arcsin(np.clip(into / np.maximum(speed, 1e-300), 0.0, 1.0))
    tilted = perturbed_normals(normal, materials.roughness[solid], velocity, noise)
    normal_speed = vec.dot(velocity, tilted)
    tangential = velocity - normal_speed[:, None] * tilted
    e = restitution(angle, solid, materials)
    out = coulomb(tangential, (1.0 + e) * np.abs(normal_speed), materials.friction[solid])
    out -= (e * normal_speed)[:, None] * tilted
    inward = np.minimum(vec.dot(out, normal), 0.0)
    return out - inward[:, None] * normal, angle


def slide(velocity: np.ndarray, normal: np.ndarray, friction: np.ndarray) -> np.ndarray:
    """(K, 3) velocities of drops sliding on surfaces of unit ``normal`` (K, 3): the approach
    along the normal is removed, and friction takes at most ``friction`` x that speed from the
    tangential velocity (Coulomb; so a drop on a slope of angle a brakes at friction g cos a)."""
    approach = np.maximum(-vec.dot(velocity, normal), 0.0)
    along = velocity + approach[:, None] * normal
    normal_part = vec.dot(along, normal)[:, None] * normal  # what is left moving away, if anything
    return coulomb(along - normal_part, approach, friction) + normal_part


@dataclass(frozen=True)
class Response:
    """How each of K contacts is answered: ``velocity`` (K, 3) m/s afterwards, incidence
    ``angle`` (K,) rad, ``outcome`` (K,) :class:`ImpactOutcome` and ``sliding`` (K,) bool
    (a sliding contact is not an impact)."""

    velocity: np.ndarray
    angle: np.ndarray
    outcome: np.ndarray
    sliding: np.ndarray


def respond(
    velocity: np.ndarray, normal: np.ndarray, solid: np.ndarray, radius: np.ndarray, materials, noise: np.ndarray
):
    """The :class:`Response` to contacts of drops of ``radius`` (K,) m arriving at ``velocity``
    (K, 3) on surfaces of unit ``normal`` (K, 3) of solids ``solid`` (K,), the normals tilted
    by ``noise`` (K, 3) (see :func:`perturbed_normals`)."""
    outgoing, angle = reflect(velocity, normal, solid, materials, noise)
    absorb = absorption.absorbing(materials, solid)
    sliding = ~absorb & (-vec.dot(velocity, normal) < materials.slide_speed[solid])
    if sliding.any():
        outgoing[sliding] = slide(velocity[sliding], normal[sliding], materials.friction[solid[sliding]])
    split = ~absorb & ~sliding & (vec.norm(velocity) > materials.split_speed[solid])
    split &= radius > materials.split_min_radius[solid]
    outcome = np.where(absorb, ImpactOutcome.ABSORB, np.where(split, ImpactOutcome.SPLIT, ImpactOutcome.REFLECT))
    return Response(outgoing, angle, outcome.astype(np.uint8), sliding)


def split_velocities(
    incoming: np.ndarray, rebound: np.ndarray, normal: np.ndarray, spread: np.ndarray, noise: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Velocities (K, 3) of the two equal halves of drops that split, and the unit tangent
    (K, 3) along which they separate.

    The halves leave with the rebound velocity +- delta t, t a random unit tangent of the
    surface (normal x ``noise``, (K, 3) standard normal, made a unit vector),
    |delta| = min(``spread`` |v_out|, sqrt(|v_in|^2 - |v_out|^2)): momentum is that of the
    rebound exactly, and kinetic energy does not rise above the incoming drop's.
    """
    spare = np.sqrt(np.maximum(vec.dot(incoming, incoming) - vec.dot(rebound, rebound), 0.0))
    tangent = vec.unit(np.cross(normal, noise))
    delta = np.minimum(spread * vec.norm(rebound), spare)[:, None] * tangent
    return rebound + delta, rebound - delta, tangent


@dataclass(frozen=True)
class SolidHits:
    """Drops' coming solid contacts, (H,) each: water ``rows``, the step fraction ``time`` of
    the contact, the unit surface ``normal`` (H, 3) facing the drop, the ``solid`` index and
    the drop's centre at ``contact`` (H, 3) m."""

    rows: np.ndarray
    time: np.ndarray
    normal: np.ndarray
    solid: np.ndarray
    contact: np.ndarray

    @classmethod
    def empty(cls) -> SolidHits:
        return cls(np.zeros(0, np.intp), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int32), np.zeros((0, 3)))

    def take(self, keep: np.ndarray) -> SolidHits:
        return SolidHits(self.rows[keep], self.time[keep], self.normal[keep], self.solid[keep], self.contact[keep])

    def join(self, other: SolidHits) -> SolidHits:
        return SolidHits(*(np.concatenate([a, b]) for a, b in zip(vars(self).values(), vars(other).values())))


@dataclass(frozen=True)
class Struck:
    """What a round's solid contacts did: the ``impacts`` (sliding contacts are none), the
    water row of each (``impact_rows``), the ``splits`` and their children's rows
    (``split_rows``, (S, 2)), the splits the capacity ``refused``, the rows whose paths
    ``changed`` (split children included), and the rows that ``slid`` (not impacts: they rest
    on the surface of unit ``slid_normal`` (L, 3) of solids ``slid_solid``)."""

    impacts: ImpactEvents
    impact_rows: np.ndarray
    splits: SplitEvents
    split_rows: np.ndarray
    refused: int
    changed: np.ndarray
    slid: np.ndarray
    slid_normal: np.ndarray
    slid_solid: np.ndarray


#: What :func:`strike` draws, keyed by drop, step and contact round (see :func:`sim.streams.purpose`).
TILT, SPLIT = 0, 1


def strike(
    model, state: State, paths: Paths, hits: SolidHits, dt: float, *, rng: Keyed, round: int, final: bool = False
) -> Struck:
    """Answer the solid contacts ``hits`` of contact ``round`` at their moments, in place:
    reflect, slide, split, or be absorbed; a ``final`` contact leaves its drop at the surface
    for the rest of the step. The normals' tilts and the splits' tangents are drawn for each
    drop (its id, the step, the round), so they do not depend on where drops are stored."""
    rows = hits.rows
    if len(rows) == 0:
        none = np.zeros((0, 2), np.intp)
        return Struck(ImpactEvents.empty(), rows, SplitEvents.empty(), none, 0, rows, rows, np.zeros((0, 3)), rows)
    water, materials = state.water, model.materials
    incoming = water.velocity[rows]
    # A moving surface: the impact is answered in its frame (relative to its velocity there).
    surface = model.solids.surface_velocity(hits.solid, hits.contact, hits.time)
    if surface is not None:
        incoming = incoming - surface
    ids = water.id[rows]
    tilt = rng.normal(state.step_index, ids, purpose(TILT, round), 3)
    response = respond(incoming, hits.normal, hits.solid, water.radius[rows], materials, tilt)
    if surface is not None:
        response = dataclasses.replace(response, velocity=response.velocity + surface)
    split_at = np.flatnonzero(response.outcome == ImpactOutcome.SPLIT)
    room = water.capacity - water.count
    refused = max(len(split_at) - room, 0)
    if refused:  # the capacity takes the splits of the drops with the lowest ids
        split_at = split_at[np.argsort(ids[split_at], kind="stable")]
        response.outcome[split_at[room:]] = ImpactOutcome.REFLECT
        split_at = np.sort(split_at[:room])
    hit = ~response.sliding
    impacts = ImpactEvents(
        particle_id=water.id[rows[hit]],
        time=state.time + hits.time[hit] * dt,
        position=hits.contact[hit],
        normal=hits.normal[hit],
        speed=vec.norm(incoming[hit]),
        velocity=incoming[hit],
        angle=response.angle[hit],
        mass=water.mass[rows[hit]],
        radius=water.radius[rows[hit]],
        solid=hits.solid[hit].astype(np.int32),
        outcome=response.outcome[hit],
    )
    absorb = response.outcome == ImpactOutcome.ABSORB
    paths.struck[rows[hit]] = True
    water.state[rows[hit & ~absorb]] = ParticleState.STRUCK
    resting = hits.contact + CONTACT_GAP * hits.normal
    water.velocity[rows] = response.velocity
    if final:
        paths.stop(rows, resting, hits.time)
    else:
        paths.restart(rows, resting, response.velocity, hits.time, dt)
        if surface is not None:  # on a moving solid: the rest of the step in its frame
            _carry(model.solids, paths, rows, resting, response.velocity - surface, hits, absorb=response.outcome)
    absorption.absorb(paths, rows[absorb], hits.contact[absorb], hits.time[absorb])
    changed = [rows[~absorb]]
    splits, children = SplitEvents.empty(), np.zeros((0, 2), np.intp)
    if len(split_at):
        noise = rng.normal(state.step_index, ids[split_at], purpose(SPLIT, round), 3)
        chosen = hits.take(split_at)
        carried = None if surface is None else surface[split_at]
        splits, children = split(
            model, state, paths, chosen, incoming[split_at], resting[split_at], dt, noise, surface=carried
        )
        if final:  # the halves stay where they split off
            every = children.ravel()
            moment = np.repeat(hits.time[split_at], 2)  # children are (row, new row) per split
            paths.stop(every, paths.at(every, moment), moment)
        changed.append(children.ravel())
    sliding = response.sliding
    slid = (rows[sliding], hits.normal[sliding], hits.solid[sliding])
    return Struck(impacts, rows[hit], splits, children, refused, np.concatenate(changed), *slid)


def _carry(solids, paths: Paths, rows, resting, relative, hits: SolidHits, absorb) -> None:
    """Drops leaving a moving solid go on at their ``relative`` (K, 3) velocity in its frame: the
    rest of their step is the straight chord to where that takes them in the frame at the
    step's end (the chord the swept test sees), so that a drop resting on a turning paddle
    rides it instead of meeting it again at once (:mod:`sim.solids.motion`)."""
    which = solids.mover_index[hits.solid]
    mine = np.flatnonzero((which >= 0) & (absorb != ImpactOutcome.ABSORB))
    if len(mine):
        end = solids.frames.carried(resting[mine], relative[mine], which[mine], hits.time[mine])
        paths.restart_to(rows[mine], resting[mine], end, hits.time[mine])


def split(
    model,
    state: State,
    paths: Paths,
    hits: SolidHits,
    incoming: np.ndarray,
    resting: np.ndarray,
    dt: float,
    noise: np.ndarray,
    surface: np.ndarray | None = None,
) -> tuple[SplitEvents, np.ndarray]:
    """Split each drop of ``hits`` (already rebounding) into two halves of equal mass, in
    place: the drop's row holds one, a new row the other; they separate along the tangent of
    ``noise`` (see :func:`split_velocities`). The children's ids follow their parents' (the
    lower parent id, the lower pair of ids), not the rows. ``incoming`` and the rebound are
    relative to a moving ``surface`` (its velocity (K, 3) m/s, None: at rest). Returns the
    splits and the children rows (K, 2)."""
    water = state.water
    rows, k = hits.rows, len(hits.rows)
    new_rows = np.arange(water.count, water.count + k)
    water.count += k
    spread = model.materials.split_spread[hits.solid]
    rebound = water.velocity[rows] if surface is None else water.velocity[rows] - surface
    velocity_a, velocity_b, tangent = split_velocities(incoming, rebound, hits.normal, spread, noise)
    if surface is not None:  # a moving surface: the halves separate in its frame
        velocity_a, velocity_b = velocity_a + surface, velocity_b + surface
    parent_id = water.id[rows].copy()
    parent_mass = water.mass[rows].copy()
    half = 0.5 * parent_mass
    for name in Particles.FIELDS:
        array = getattr(water, name)
        array[new_rows] = array[rows]
    paths.copy_rows(rows, new_rows)
    paths.braked[new_rows] = 0.0  # the parent's braking stays with one half
    water.mass[rows], water.mass[new_rows] = half, parent_mass - half
    water.radius[rows], water.radius[new_rows] = model.water_radius(half), model.water_radius(parent_mass - half)
    water.velocity[rows], water.velocity[new_rows] = velocity_a, velocity_b
    water.position[rows] = resting + water.radius[rows, None] * tangent
    water.position[new_rows] = resting - water.radius[new_rows, None] * tangent
    water.state[rows] = water.state[new_rows] = ParticleState.SPLIT
    water.parent_id[rows] = water.parent_id[new_rows] = parent_id
    fresh = state.take_ids(2 * k)
    rank = np.empty(k, dtype=np.intp)
    rank[np.argsort(parent_id, kind="stable")] = np.arange(k)
    water.id[rows], water.id[new_rows] = fresh[2 * rank], fresh[2 * rank + 1]
    for part in (rows, new_rows):
        paths.restart(part, water.position[part], water.velocity[part], hits.time, dt)
    children = np.stack([rows, new_rows], axis=1)
    splits = SplitEvents(
        parent_id=parent_id,
        child_id=np.stack([water.id[rows], water.id[new_rows]], axis=1),
        time=state.time + hits.time * dt,
        position=resting,
        normal=hits.normal,
        speed=vec.norm(incoming),
        mass=parent_mass,
    )
    return splits, children


def counts(impacts: ImpactEvents, splits: SplitEvents, refused: int) -> dict[str, int]:
    """The declared counts of a step's impacts and splits."""
    outcomes = np.bincount(impacts.outcome, minlength=len(ImpactOutcome))
    return {
        IMPACTS: len(impacts),
        IMPACTS_SPLIT: int(outcomes[ImpactOutcome.SPLIT]),
        IMPACTS_ABSORBED: int(outcomes[ImpactOutcome.ABSORB]),
        SPLITS: len(splits),
        OVERFLOW_SPLIT: refused,
    }
