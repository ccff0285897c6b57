"""Actor-specific blendshapes and correctives from a template rig (paper, section 7, Fig. 7).

A generic template blendshape rig (the 53 ICT expressions) is applied to the actor's neutral (the
index's). For each single shape, and for combinations of shapes (pairs, triples), the bundles are
evaluated on the template result and reconstructed with local geometric indexing from the actor's
dataset. The reconstructions of the singles are the actor's blendshapes; a combination's
reconstruction minus the sum of its singles' is its corrective shape, so that

    actor rig(w) = neutral + sum_k w_k B_k + sum_c (prod_{k in c} w_k) C_c

reproduces the reconstruction at the combinations' full weights. The template combination (a linear
sum, with its pinching and over-deformation) is only the source of bundle positions; what comes
back is built from the actor's own captured shapes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lgi_gpu.core.model import BundleLayout
from lgi_gpu.datasets.ict import load_ict_face
from lgi_gpu.datasets.obj_folder import write_obj
from lgi_gpu.io.export import write_npz

__all__ = ["ActorRig", "DEFAULT_COMBINATIONS", "build_actor_rig", "write_rig", "parse_combinations"]

#: Combinations often animated together (Fig. 7: sneer + snarl + upper lip raiser for anger), and
#: the jaw with the lip shapes it is keyed with.
DEFAULT_COMBINATIONS: tuple[tuple[str, ...], ...] = (
    ("noseSneer_L", "mouthUpperUp_L"),
    ("noseSneer_R", "mouthUpperUp_R"),
    ("noseSneer_L", "mouthUpperUp_L", "cheekSquint_L"),
    ("noseSneer_R", "mouthUpperUp_R", "cheekSquint_R"),
    ("mouthSmile_L", "cheekSquint_L"),
    ("mouthSmile_R", "cheekSquint_R"),
    ("jawOpen", "mouthFunnel"),
    ("jawOpen", "mouthSmile_L", "mouthSmile_R"),
    ("browInnerUp_L", "browInnerUp_R", "browDown_L", "browDown_R"),
)


@dataclass(frozen=True, eq=False)
class ActorRig:
    """An actor-specific rig.

    Attributes
    ----------
    neutral : (V, 3) float64
    names : tuple of K str
    blendshapes : (K, V, 3) float64
        Reconstructed single shapes, as displacements from ``neutral``.
    combinations : tuple of tuples of str
    correctives : (C, V, 3) float64
        Combination reconstruction minus the sum of its singles' reconstructions.
    combination_shapes : (C, V, 3) float64
        The combinations' reconstructions, as displacements.
    template_residual : (K + C,) float64
        Max bundle distance of each reconstruction to the template's bundles (dataset units): the
        reconstruction interpolates the bundles, so this is ~0 where every bundle was inside a tet.
    """

    neutral: np.ndarray
    names: tuple[str, ...]
    blendshapes: np.ndarray
    combinations: tuple[tuple[str, ...], ...]
    correctives: np.ndarray
    combination_shapes: np.ndarray
    template_residual: np.ndarray

    def combination_name(self, c: int) -> str:
        return "+".join(self.combinations[c])

    def evaluate(self, weights) -> np.ndarray:
        """(V, 3) positions of the rig at one weight vector over ``names``."""
        weights = np.asarray(weights, dtype=np.float64)
        out = self.neutral + np.tensordot(weights, self.blendshapes, 1)
        for c, members in enumerate(self.combinations):
            out += np.prod([weights[self.names.index(m)] for m in members]) * self.correctives[c]
        return out


def parse_combinations(text: str) -> tuple[tuple[str, ...], ...]:
    """``"a+b,c+d+e"`` -> ``(("a", "b"), ("c", "d", "e"))``."""
    combos = []
    for part in text.split(","):
        members = tuple(m.strip() for m in part.split("+") if m.strip())
        if members:
            combos.append(members)
    return tuple(combos)


def build_actor_rig(index, *, template=None, names=None, combinations=DEFAULT_COMBINATIONS, singles=None,
                    backend: str = "numpy", progress: bool = False) -> ActorRig:
    """Reconstruct a template rig's singles and combinations on the index's actor.

    Parameters
    ----------
    index : LgiIndex
        Built from the actor's dataset; its neutral is the actor's.
    template : (K, V, 3) float array, optional
        Template blendshape displacements on the index's topology; default the 53 ICT expressions.
    names : sequence of K str, optional
        Their names (default the ICT expression names).
    combinations : sequence of sequences of str
        Shapes to combine (each at full weight); unknown names raise ValueError.
    singles : sequence of str, optional
        Reconstruct only these template shapes (and the combinations' members), in template order;
        default all.
    backend : str
        Solve backend.

    Returns
    -------
    ActorRig
    """
    from lgi_gpu.core.pipeline import SolveParams, solve  # heavy, imported on use: loads potpourri3d

    if template is None:
        face = load_ict_face()
        template, names = face.expressions, face.expression_names if names is None else names
    template = np.asarray(template, dtype=np.float64)
    names = tuple(str(n) for n in names)
    neutral = np.asarray(index.neutral, dtype=np.float64)
    if template.ndim != 3 or template.shape[1:] != neutral.shape or len(names) != template.shape[0]:
        raise ValueError(f"template must be ({len(names)}, {neutral.shape[0]}, 3) displacements on the index's "
                         f"topology, got {template.shape}")
    combinations = tuple(tuple(str(m) for m in combo) for combo in combinations)
    if singles is not None:
        wanted = set(str(n) for n in singles) | {m for combo in combinations for m in combo}
        unknown = sorted(wanted - set(names))
        if unknown:
            raise ValueError(f"template shapes {unknown[:5]} are not in the template")
        keep = [k for k, n in enumerate(names) if n in wanted]
        template, names = template[keep], tuple(names[k] for k in keep)
    for combo in combinations:
        unknown = [m for m in combo if m not in names]
        if unknown or len(combo) < 2 or len(set(combo)) != len(combo):
            raise ValueError(f"combination {'+'.join(combo)!r}: needs 2 or more distinct template shapes"
                             + (f"; unknown {unknown}" if unknown else ""))
    member_ids = [[names.index(m) for m in combo] for combo in combinations]
    combos = np.array([template[ids].sum(axis=0) for ids in member_ids]).reshape(-1, *neutral.shape)
    targets = neutral[None] + np.concatenate([template, combos])
    layout = BundleLayout(tuple(str(n) for n in index.bundle_names), index.bundle_triangles,
                          index.bundle_barycentric)
    bundles = layout.positions(targets)
    # Frames are independent shapes, not a performance: no temporal criterion.
    result = solve(index, bundles, backend=backend, params=SolveParams(method="paper", temporal_weight=0.0), progress=progress)
    shapes = result.vertices - neutral[None]
    singles, combined = shapes[: len(names)], shapes[len(names):]
    correctives = np.array([combined[c] - singles[ids].sum(axis=0) for c, ids in enumerate(member_ids)])
    correctives = correctives.reshape(len(combinations), *neutral.shape)
    residual = np.linalg.norm(layout.positions(result.vertices) - bundles, axis=2).max(axis=1)
    return ActorRig(neutral=neutral, names=names, blendshapes=singles, combinations=combinations,
                    correctives=correctives, combination_shapes=combined, template_residual=residual)


def write_rig(rig: ActorRig, folder, faces, uv=None, face_uv=None) -> dict:
    """Write a rig: ``neutral.obj``, ``blendshapes/<name>.obj`` (neutral + shape),
    ``correctives/<a>+<b>.obj`` (neutral + corrective delta) and ``rig.npz``, each atomically.

    ``rig.npz`` holds ``neutral``, ``names``, ``blendshapes``, ``combination_names``,
    ``combination_members`` (C, M) int, -1 padded, ``correctives``, ``combination_shapes``,
    ``faces``, and ``uv``/``face_uv`` when given. No pickle needed to read it.

    Returns
    -------
    dict with ``npz`` (Path), ``blendshapes`` and ``correctives`` (lists of Path), ``neutral`` (Path)
    """

    folder = Path(folder)
    (folder / "blendshapes").mkdir(parents=True, exist_ok=True)
    (folder / "correctives").mkdir(parents=True, exist_ok=True)
    write_obj(folder / "neutral.obj", rig.neutral, faces, uv=uv, face_uv=face_uv)
    shape_paths = []
    for name, shape in zip(rig.names, rig.blendshapes):
        shape_paths.append(folder / "blendshapes" / f"{name}.obj")
        write_obj(shape_paths[-1], rig.neutral + shape, faces, uv=uv, face_uv=face_uv)
    corrective_paths = []
    for c, delta in enumerate(rig.correctives):
        corrective_paths.append(folder / "correctives" / f"{rig.combination_name(c)}.obj")
        write_obj(corrective_paths[-1], rig.neutral + delta, faces, uv=uv, face_uv=face_uv)
    width = max((len(c) for c in rig.combinations), default=0)
    members = np.full((len(rig.combinations), width), -1, dtype=np.int64)
    for c, combo in enumerate(rig.combinations):
        members[c, : len(combo)] = [rig.names.index(m) for m in combo]
    arrays = dict(neutral=rig.neutral, names=np.array(rig.names), blendshapes=rig.blendshapes,
                  combination_names=np.array([rig.combination_name(c) for c in range(len(rig.combinations))],
                                             dtype=str).reshape(-1),
                  combination_members=members, correctives=rig.correctives,
                  combination_shapes=rig.combination_shapes, faces=np.asarray(faces))
    if uv is not None:
        arrays.update(uv=np.asarray(uv), face_uv=np.asarray(face_uv))
    npz = write_npz(folder / "rig.npz", **arrays)
    return {"npz": npz, "blendshapes": shape_paths, "correctives": corrective_paths, "neutral": folder / "neutral.obj"}
