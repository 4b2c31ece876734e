"""The compiled join search (estimation._join_kernel) against the Python reference
(tests/reference/join_search.py): the same orders, extensions, vertices, misses and node counts,
on the join faces of generated sections — exact, off-grid normals and noisy with the instrument's
gaps, with and without fillers and misses allowed, and with the second chance's options (at least
one filler; "either" occluders' left readings placing things) — on sections of up to 16 faces,
the most the estimator searches (EstimateOptions.max_search_faces)."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.estimator import extract_faces, join_faces
from estimation.experiment import GeneratorSettings, instrument_mask, random_section
from estimation.forward import visible_measure
from estimation.join import JoinFace, search_joins
from tests.reference.join_search import search_joins as reference_search

MAX_FACES = 16  # EstimateOptions.max_search_faces: more and the estimator searches no join


def _section_faces(seed: int, kind: str) -> list[JoinFace]:
    rng = np.random.default_rng(seed)
    gen = GeneratorSettings(on_grid=kind != "off-grid")
    if kind == "many":
        gen = GeneratorSettings(n_min=12, n_max=MAX_FACES)
    p = random_section(rng, 1.0, gen)
    V = visible_measure(p, 1.0)
    top = float(V.max())
    noise = (0.0, 0.0)
    if kind == "noisy":
        V = V * (1 + 0.01 * rng.standard_normal(V.shape)) + 1e-3 * top * rng.standard_normal(
            V.shape
        )
        V[~instrument_mask(1.0)] = np.nan
        noise = (1e-3 * top, 0.01)
    return join_faces(extract_faces(V, 1.0, noise, top), noise, 1.0)


def _same(a, b) -> bool:
    return (
        a.orders == b.orders
        and a.nodes == b.nodes
        and a.exhausted == b.exhausted
        and a.misses == b.misses
        and all(
            np.allclose(x, y, rtol=0, atol=1e-12)
            for x, y in zip(a.extensions, b.extensions, strict=True)
        )
        and all(
            x.shape == y.shape and np.allclose(x, y, rtol=0, atol=1e-12)
            for x, y in zip(a.vertices, b.vertices, strict=True)
        )
    )


@pytest.mark.parametrize(
    "kind, seeds, max_nodes",
    [
        ("exact", range(0, 10), 5_000),
        ("off-grid", range(10, 16), 5_000),
        ("noisy", range(20, 26), 5_000),
        # 12 to 16 faces (the reference is slow there: a few sections and fewer nodes): 16 faces
        # cut by the node budget, 13 and 12 with joins
        ("many", (33, 54, 69), 2_000),
    ],
)
def test_compiled_search_finds_what_the_reference_finds(kind, seeds, max_nodes):
    found = 0
    for seed in seeds:
        faces = _section_faces(seed, kind)
        assert len(faces) <= MAX_FACES
        for allow, gaps, min_gaps, either in (
            (0, 0, 0, 0),
            (1, 0, 0, 0),
            (0, 2, 0, 0),
            (0, 2, 1, 1),
        ):
            kw = dict(
                max_joins=64,
                max_nodes=max_nodes,
                allow_misses=allow,
                max_gaps=gaps,
                min_gaps=min_gaps,
                either_left=bool(either),
            )
            ref = reference_search(faces, **kw)
            got = search_joins(faces, **kw)
            assert _same(ref, got), (seed, allow, gaps, ref.orders[:3], got.orders[:3])
            found += len(ref.orders)
    assert found > 0  # the comparison saw joins, not only empty results


def test_compiled_search_stops_at_its_node_budget_like_the_reference():
    faces = next(f for s in range(40) if len(f := _section_faces(s, "exact")) >= 7)
    ref = reference_search(faces, max_nodes=50)
    got = search_joins(faces, max_nodes=50)
    assert not got.exhausted and got.nodes == ref.nodes == 51
    assert _same(ref, got)


def test_compiled_search_keeps_to_its_deadline():
    import time

    faces = next(f for s in range(40) if len(f := _section_faces(s, "noisy")) >= 8)
    t = time.perf_counter()
    got = search_joins(faces, max_nodes=10**9, max_gaps=2, allow_misses=2, deadline=t)
    assert not got.exhausted and got.nodes <= 128
