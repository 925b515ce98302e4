"""The one event schema. :meth:`asm_rs.Simulation.events` and
:meth:`~asm_rs.Simulation.take_events` give every column for every event (null where it does
not apply or was not computed); a run folder's ``collisions`` table holds the collision rows
with the same columns, without ``kind`` and without the groups its scene did not ask for
(``response``, ``pre_state``). Each column is defined in ``docs/observables.md``."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

#: (name, type, group): group "event" is always there, "response" and "pre_state" only where
#: computed (see Simulation.set_observe and the scene's [observables.collisions])
COLUMNS: list[tuple[str, pa.DataType, str]] = [
    ("id", pa.int64(), "event"),
    ("kind", pa.string(), "event"),
    ("collision", pa.int64(), "event"),
    ("strain", pa.float64(), "event"),
    ("i", pa.int64(), "event"),
    ("k", pa.int64(), "event"),
    ("v_coll", pa.float64(), "event"),
    ("f_coll", pa.float64(), "response"),
    ("omega_v", pa.float64(), "response"),
    ("omega_c", pa.float64(), "response"),
    ("delta_sigma", pa.float64(), "response"),
    ("singular", pa.bool_(), "response"),
    ("n_opened", pa.int64(), "event"),
    ("open_i", pa.list_(pa.int64()), "event"),
    ("open_k", pa.list_(pa.int64()), "event"),
    ("f_open", pa.list_(pa.float64()), "event"),
    ("pressure", pa.float64(), "pre_state"),
    ("shear_stress", pa.float64(), "pre_state"),
    ("z", pa.float64(), "pre_state"),
    ("z_rattler_free", pa.float64(), "pre_state"),
    ("delta_z", pa.float64(), "pre_state"),
    ("n_rattlers", pa.int64(), "pre_state"),
    ("f_min", pa.float64(), "pre_state"),
    ("rms_vna", pa.float64(), "pre_state"),
    ("n_contacts", pa.int64(), "pre_state"),
]

EVENT_SCHEMA = pa.schema([(name, t) for name, t, _ in COLUMNS])


def event_table(c: dict[str, Any], dim: int, first_collision: int, rows: np.ndarray | None = None,
                groups: tuple[str, ...] = ("event", "response", "pre_state"), kind: bool = True) -> pa.Table:
    """The events of the engine's raw columns ``c`` (rows ``rows``, default all) in the event
    schema. Collisions are numbered from ``first_collision`` in log order; ``groups`` and
    ``kind`` select the columns."""
    coll = np.asarray(c["is_collision"], dtype=bool)
    number = np.where(coll, first_collision + np.cumsum(coll) - 1, -1)
    sel = np.arange(len(coll)) if rows is None else np.asarray(rows, dtype=np.int64)
    coll, number = coll[sel], number[sel]
    has_pre = np.asarray(c["has_pre"], dtype=bool)[sel]

    def floats(name: str, valid: np.ndarray) -> pa.Array:
        v = np.asarray(c[name], dtype=np.float64)[sel]
        return pa.array(v, mask=~valid | np.isnan(v))

    def ints(v: np.ndarray, valid: np.ndarray) -> pa.Array:
        return pa.array(np.asarray(v)[sel].astype(np.int64), mask=~valid)

    def lists(name: str, t: pa.DataType) -> pa.Array:
        return pa.array([c[name][j] if coll[n] else None for n, j in enumerate(sel)], pa.list_(t))

    z_rf = np.asarray(c["z_rattler_free"], dtype=np.float64)
    make = {
        "id": lambda: pa.array(np.asarray(c["id"])[sel].astype(np.int64)),
        "kind": lambda: pa.array(np.where(coll, "collision", "opening").tolist(), pa.string()),
        "collision": lambda: pa.array(number.astype(np.int64), mask=~coll),
        "strain": lambda: pa.array(np.asarray(c["strain"], dtype=np.float64)[sel]),
        "i": lambda: pa.array(np.asarray(c["i"])[sel].astype(np.int64)),
        "k": lambda: pa.array(np.asarray(c["k"])[sel].astype(np.int64)),
        "v_coll": lambda: floats("v_coll", coll),
        "f_coll": lambda: floats("f_coll", coll),
        "omega_v": lambda: floats("omega_v", coll),
        "omega_c": lambda: floats("omega_c", coll),
        "delta_sigma": lambda: floats("delta_sigma", coll),
        # known wherever the response was computed (f_coll or the singular flag set)
        "singular": lambda: pa.array(np.asarray(c["singular"], dtype=bool)[sel],
                                     mask=~coll | (np.isnan(np.asarray(c["f_coll"], dtype=np.float64)[sel])
                                                   & ~np.asarray(c["singular"], dtype=bool)[sel])),
        "n_opened": lambda: ints(c["n_opened"], coll),
        "open_i": lambda: lists("open_i", pa.int64()),
        "open_k": lambda: lists("open_k", pa.int64()),
        "f_open": lambda: lists("f_open", pa.float64()),
        "pressure": lambda: floats("pressure", has_pre),
        "shear_stress": lambda: floats("shear_stress", has_pre),
        "z": lambda: floats("z", has_pre),
        "z_rattler_free": lambda: floats("z_rattler_free", has_pre),
        # δz = 2D − z over the rattler-free particles; null where every particle is a rattler
        "delta_z": lambda: pa.array(np.where(z_rf > 0, 2.0 * dim - z_rf, np.nan)[sel],
                                    mask=~has_pre | ~(z_rf[sel] > 0)),
        "n_rattlers": lambda: ints(np.nan_to_num(np.asarray(c["n_rattlers"], dtype=np.float64)), has_pre),
        "f_min": lambda: floats("f_min", has_pre),
        "rms_vna": lambda: floats("rms_vna", has_pre),
        "n_contacts": lambda: ints(np.nan_to_num(np.asarray(c["n_contacts"], dtype=np.float64)), has_pre),
    }
    names = [(n, t) for n, t, g in COLUMNS if g in groups and (kind or n != "kind")]
    return pa.Table.from_arrays([make[n]() for n, _ in names], schema=pa.schema(names))
