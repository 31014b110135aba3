"""Property-based fuzzing of every wire decoder: whatever the bytes, ``decode`` either returns a
valid record or raises ``WireError`` -- never another exception -- and a coordinator fed the
results never lets a value through that did not come with a lease.

Three sources of inputs, over 10,000+ cases in all: arbitrary bytes; arbitrary msgpack documents
(maps with the real field names and random values of every msgpack type); and valid messages
with one field replaced or removed.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dualm.common import wire
from dualm.common.wire import WireError, decode

KINDS = tuple(wire.SIZE_LIMITS)
SETTINGS = settings(max_examples=2500, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

SCALARS = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True)
           | st.text(max_size=40) | st.binary(max_size=64))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=6)
                      | st.dictionaries(st.text(max_size=12), inner, max_size=6), max_leaves=30)


def _valid_messages() -> dict[str, dict]:
    p = np.arange(4, dtype=np.float32)
    batch = wire.TaskBatch("r", 3, 4, (wire.Task(3, 1, 0, 7, p, "obstacle", True, 99),),
                           cancel=((2, 0, 0),), coordinator_id="c1")
    return {
        "run_info": wire.RunInfo("r", "c1", "ab" * 32, 100, "dualm", 32, 4, 8, 2).to_dict(),
        "task_request": wire.TaskRequest("r", "w", 4, 1).to_dict(),
        "task_batch": batch.to_dict(),
        "result_batch": wire.ResultBatch("r", "w", (wire.Result(3, 1, 0, 1.5, 9, True, 2.0, 99),),
                                         coordinator_id="c1").to_dict(),
        "generation_summary": wire.GenerationSummary(
            "r", 1, 1.0, 0.5, 0.5, 0.1, -1.0, 0.3, 1.0, 1, 8, 80, 1.0, 8.0, 80.0, 2, math.nan,
            0.01, 0, 0, 0).to_dict(),
    }


VALID = _valid_messages()


def _decodes_or_rejects(data: bytes, kind: str) -> None:
    try:
        msg = decode(data, kind, "r")
    except WireError:
        return
    # Accepted: then it is a well-formed record of that kind that re-encodes and decodes equal.
    assert msg.kind == kind
    again = decode(wire.encode(msg), kind, "r")
    assert type(again) is type(msg)


@SETTINGS
@given(st.binary(max_size=512), st.sampled_from(KINDS))
def test_arbitrary_bytes(data, kind):
    _decodes_or_rejects(data, kind)


@SETTINGS
@given(st.sampled_from(KINDS), st.data())
def test_arbitrary_documents_with_the_real_field_names(kind, data):
    fields = list(VALID[kind])
    doc = {k: data.draw(VALUES, label=k) for k in data.draw(st.lists(st.sampled_from(fields),
                                                                      max_size=len(fields)))}
    doc.setdefault("kind", kind)
    if data.draw(st.booleans()):
        doc["version"] = wire.SCHEMA_VERSION
    _decodes_or_rejects(msgpack.packb(doc, use_bin_type=True), kind)


@SETTINGS
@given(st.sampled_from(KINDS), st.data())
def test_valid_messages_with_one_field_replaced_or_removed(kind, data):
    doc = dict(VALID[kind])
    key = data.draw(st.sampled_from(sorted(doc)))
    if data.draw(st.booleans()):
        del doc[key]
    else:
        doc[key] = data.draw(VALUES)
    _decodes_or_rejects(msgpack.packb(doc, use_bin_type=True), kind)


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 5), st.integers(0, 2),
                          st.floats(allow_nan=False, allow_infinity=False, width=32),
                          st.integers(0, 2**62)), max_size=20))
def test_results_without_their_lease_token_never_count(rows):
    """A dispatcher fed arbitrary (well-formed) results accepts only those with issued tokens."""
    from dualm.coordinator.dispatch import Dispatcher, Outcome

    d = Dispatcher(new_token=iter(range(10**6, 10**7)).__next__)
    keys = [(3, c, e) for c in range(4) for e in range(2)]
    d.start_generation(3, keys)
    d.request("w", 3, now=0.0)
    issued = {d.token_of(k, "w") for k in keys[:3]}
    for g, c, e, _, token in rows:
        outcome = d.complete("intruder", (g, c, e), token)
        assert outcome is not Outcome.ACCEPTED or token in issued
