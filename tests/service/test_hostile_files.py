"""Hostile files: every parser, fed any bytes, gives a valid geometry or a typed error; never a crash or a hang.

The contract of service.files.ingest.ingest (what the upload path runs in its parser process): it
returns a GeometryInfo whose .npz reloads with the same counts, or raises
solver.InvalidGeometryError (an UnsupportedFormatError included). Anything else would be a 500.

Inputs are hypothesis-generated: random bytes, valid files with flipped, inserted or cut bytes,
valid files whose header numbers are replaced by huge or negative ones, and structured PLY and
glTF headers with random counts. Examples are bounded so the whole file runs in seconds.
Allocation bombs (a few hundred bytes declaring gigabytes) are also checked under a memory cap
in a child process, so a regression fails the test instead of exhausting the machine.
"""
from __future__ import annotations

import base64
import json
import os
import re
import struct
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import solver
from service.files.ingest import ingest, load_stored

from .helpers import PROBLEM_JSON, child_env, upload

MAX_VERTICES = 5000
EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "60"))
"""Examples per fuzz test; FUZZ_EXAMPLES=2000 for a long run."""
FUZZ = settings(max_examples=EXAMPLES, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])


def _mesh() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=1)  # 42 vertices, 80 faces


def _gltf(mesh) -> bytes:
    return trimesh.exchange.gltf.export_gltf(trimesh.Scene(mesh), embed_buffers=True)["model.gltf"]


def _seeds() -> dict[str, tuple[str, bytes]]:
    m = _mesh()
    return {
        "ply-ascii": ("ply", m.export(file_type="ply", encoding="ascii")),
        "ply-binary": ("ply", m.export(file_type="ply", encoding="binary")),
        "obj": ("obj", m.export(file_type="obj").encode() if isinstance(m.export(file_type="obj"), str)
                else m.export(file_type="obj")),
        "off": ("off", m.export(file_type="off").encode()),
        "stl-binary": ("stl", m.export(file_type="stl")),
        "stl-ascii": ("stl", m.export(file_type="stl_ascii").encode()),
        "glb": ("glb", m.export(file_type="glb")),
        "gltf": ("gltf", _gltf(m)),
        "xyz": ("xyz", "\n".join(f"{x:.5f} {y:.5f} {z:.5f}" for x, y, z in m.vertices).encode()),
    }


SEEDS = _seeds()
FORMATS = sorted({ft for ft, _ in SEEDS.values()})
TRIED = {"count": 0}


def _check_contract(tmp_path, data: bytes, file_type: str) -> None:
    TRIED["count"] += 1
    upload_path, out = tmp_path / "upload.bin", tmp_path / "out.npz"
    upload_path.write_bytes(data)
    out.unlink(missing_ok=True)
    try:
        info = ingest(str(upload_path), file_type, str(out), MAX_VERTICES)
    except solver.InvalidGeometryError as exc:
        assert str(exc), "a typed error needs a message"
        assert not out.exists(), "a rejected file left a geometry behind"
        return
    assert info.kind in ("mesh", "points") and 4 <= info.num_vertices <= MAX_VERTICES
    stored = load_stored(out)
    assert len(stored.vertices) == info.num_vertices and np.isfinite(stored.vertices).all()
    if stored.faces is not None:
        assert stored.faces.min() >= 0 and stored.faces.max() < info.num_vertices


@st.composite
def mutated(draw, seed: bytes) -> bytes:
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "insert", "delete", "truncate", "numbers"]))
        if not data:
            break
        pos = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[pos] = draw(st.integers(0, 255))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[pos:pos + draw(st.integers(1, 64))]
        elif op == "truncate":
            del data[pos:]
        else:  # replace every number in the first bytes (headers) by a hostile one
            big = draw(st.sampled_from([b"0", b"-1", b"4294967296", b"1000000000", b"99999999999999999999",
                                        b"nan", b"1e308", b"-7"]))
            head = re.sub(rb"\d+", lambda _m, big=big: big if draw(st.booleans()) else _m.group(0), bytes(data[:400]))
            data[:400] = head
    return bytes(data)


@pytest.mark.parametrize("seed", sorted(SEEDS))
@FUZZ
@given(data=st.data())
def test_mutated_files_give_a_geometry_or_a_typed_error(tmp_path, seed, data):
    file_type, content = SEEDS[seed]
    _check_contract(tmp_path, data.draw(mutated(content)), file_type)


@pytest.mark.parametrize("file_type", FORMATS)
@settings(FUZZ, max_examples=max(1, EXAMPLES // 2))
@given(blob=st.binary(max_size=2048))
def test_random_bytes_give_a_typed_error(tmp_path, file_type, blob):
    _check_contract(tmp_path, blob, file_type)


PLY_TYPES = ["char", "uchar", "short", "ushort", "int", "uint", "float", "double"]


@st.composite
def ply_files(draw) -> bytes:
    binary = draw(st.booleans())
    lines = ["ply", "format binary_little_endian 1.0" if binary else "format ascii 1.0"]
    for name in draw(st.lists(st.sampled_from(["vertex", "face", "edge", "junk"]), min_size=1, max_size=3)):
        lines.append(f"element {name} {draw(st.sampled_from([0, 1, 3, 4, 10, 10**9, 2**31, 2**40]))}")
        for prop in draw(st.lists(st.sampled_from(["x", "y", "z", "vertex_indices", "red"]), max_size=4)):
            if prop == "vertex_indices":
                lines.append(f"property list {draw(st.sampled_from(['uchar', 'uint', 'int']))} int {prop}")
            else:
                lines.append(f"property {draw(st.sampled_from(PLY_TYPES))} {prop}")
    lines.append("end_header")
    body = draw(st.binary(max_size=512)) if binary else \
        "\n".join(" ".join(str(draw(st.integers(-5, 300))) for _ in range(3))
                  for _ in range(draw(st.integers(0, 30)))).encode()
    return ("\n".join(lines) + "\n").encode() + body


@FUZZ
@given(data=ply_files())
def test_structured_ply_headers(tmp_path, data):
    _check_contract(tmp_path, data, "ply")


HUGE = st.sampled_from([0, 1, 3, 36, 10**6, 10**9, 2**32, 2**53])


@st.composite
def gltf_docs(draw) -> dict:
    n = draw(st.integers(1, 3))
    doc = {"asset": {"version": "2.0"},
           "buffers": [{"byteLength": draw(HUGE)} for _ in range(n)],
           "bufferViews": [{"buffer": draw(st.integers(0, n)), "byteOffset": draw(st.sampled_from([0, 4, 2**40])),
                            "byteLength": draw(HUGE)} for _ in range(draw(st.integers(0, 3)))],
           "accessors": [], "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": draw(
               st.sampled_from([0, 4]))}]}], "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    for _ in range(draw(st.integers(1, 3))):
        acc = {"componentType": draw(st.sampled_from([5120, 5123, 5125, 5126, 1])), "count": draw(HUGE),
               "type": draw(st.sampled_from(["SCALAR", "VEC3", "MAT4", "BOGUS"]))}
        if doc["bufferViews"] and draw(st.booleans()):
            acc["bufferView"] = draw(st.integers(0, len(doc["bufferViews"])))
        if draw(st.integers(0, 4)) == 0:
            acc["sparse"] = {"count": draw(HUGE), "indices": {"bufferView": 0, "componentType": 5125},
                             "values": {"bufferView": 0}}
        doc["accessors"].append(acc)
    if len(doc["accessors"]) > 1 and doc["meshes"][0]["primitives"][0]["mode"] == 4:
        doc["meshes"][0]["primitives"][0]["indices"] = 1
    return doc


def _glb_of(doc: dict, payload: bytes) -> bytes:
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    payload += b"\0" * (-len(payload) % 4)
    chunks = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(payload), b"BIN\0") + payload
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


@FUZZ
@given(doc=gltf_docs(), payload=st.binary(max_size=256))
def test_structured_gltf_and_glb(tmp_path, doc, payload):
    _check_contract(tmp_path, _glb_of(doc, payload), "glb")
    embedded = json.loads(json.dumps(doc))
    embedded["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(payload).decode()
    _check_contract(tmp_path, json.dumps(embedded).encode(), "gltf")


# --------------------------------------------------------------------------------------- bombs
def _bombs() -> dict[str, tuple[str, bytes]]:
    xyz_head = b"element vertex 1000000000\nproperty float x\nproperty float y\nproperty float z\n"
    accessor = {"componentType": 5126, "count": 3 * 10**8, "type": "VEC3"}
    base = {"asset": {"version": "2.0"}, "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": 0}]}],
            "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0}
    return {
        "ply ascii, 10^9 vertices": ("ply", b"ply\nformat ascii 1.0\n" + xyz_head + b"end_header\n0 0 0\n1 0 0\n"),
        "ply binary, 10^9 vertices": ("ply", b"ply\nformat binary_little_endian 1.0\n" + xyz_head +
                                      b"end_header\n" + b"\0" * 120),
        "ply, 10^12 empty rows": ("ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\n"
                                  b"property float y\nproperty float z\nelement junk 1000000000000\nend_header\n"
                                  + b"\0" * 48),
        "off, 10^9 vertices": ("off", b"OFF\n1000000000 1000000000 0\n0 0 0\n1 0 0\n0 1 0\n"),
        "glb, 4 GB buffer": ("glb", _glb_of({**base, "buffers": [{"byteLength": 4 * 10**9}],
                                            "bufferViews": [{"buffer": 0, "byteLength": 4 * 10**9}],
                                            "accessors": [{**accessor, "bufferView": 0}]}, b"\0" * 64)),
        "glb, zero-filled 3*10^8 accessor": ("glb", _glb_of({**base, "buffers": [{"byteLength": 64}],
                                                            "accessors": [accessor]}, b"\0" * 64)),
        "glb, sparse 3*10^8 accessor": ("glb", _glb_of({**base, "buffers": [{"byteLength": 64}],
                                                       "bufferViews": [{"buffer": 0, "byteLength": 64}],
                                                       "accessors": [{**accessor, "sparse": {
                                                           "count": 1, "indices": {"bufferView": 0,
                                                                                   "componentType": 5125},
                                                           "values": {"bufferView": 0}}}]}, b"\0" * 64)),
        "xyz, more points than the limit": ("xyz", b"0 0 1\n" * (MAX_VERTICES + 10)),
    }


def _position_of_type(kind: str) -> bytes:
    doc = {"asset": {"version": "2.0"}, "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "mode": 0}]}],
           "nodes": [{"mesh": 0}], "scenes": [{"nodes": [0]}], "scene": 0, "buffers": [{"byteLength": 64}],
           "bufferViews": [{"buffer": 0, "byteLength": 64}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": 1, "type": kind}]}
    return _glb_of(doc, b"\0" * 64)


FOUND = {
    # inputs the fuzzing found that once escaped the loader untyped (a 500 over HTTP); kept as regressions
    "glb POSITION as MAT4": ("glb", _position_of_type("MAT4")),
    "glb POSITION as SCALAR": ("glb", _position_of_type("SCALAR")),
    "glb POSITION as VEC2": ("glb", _position_of_type("VEC2")),
}


@pytest.mark.parametrize("name", list(FOUND))
def test_inputs_found_by_fuzzing(tmp_path, name):
    _check_contract(tmp_path, FOUND[name][1], FOUND[name][0])


BOMBS = _bombs()


def test_allocation_bombs_are_refused_before_allocating(tmp_path):
    """Each bomb through ingest, in a child capped at 1.5 GB of address space: refused by the header check
    (its message names what was declared), and the child's peak memory stays small."""
    for name, (file_type, data) in BOMBS.items():
        (tmp_path / f"{len(name)}-{file_type}").write_bytes(data)
    script = textwrap.dedent(f"""
        import resource, sys, time
        resource.setrlimit(resource.RLIMIT_AS, (1536 << 20, 1536 << 20))
        import solver
        from service.files.ingest import ingest
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        for path, file_type in {[(str(tmp_path / f"{len(n)}-{ft}"), ft) for n, (ft, _) in BOMBS.items()]!r}:
            try:
                ingest(path, file_type, path + ".npz", {MAX_VERTICES})
            except solver.InvalidGeometryError as exc:
                print("REFUSED" if ("declares" in str(exc) or "limit" in str(exc)) else "FAILED", exc)
                continue
            print("PASSED", path)
        print("PEAK_MB", (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
    """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, env=child_env())
    assert r.returncode == 0, r.stderr
    *lines, peak = r.stdout.splitlines()
    assert len(lines) == len(BOMBS) and all(line.startswith("REFUSED") for line in lines), r.stdout
    assert int(peak.split()[1]) < 100, peak


def test_bombs_and_fuzz_through_the_upload_path(shared_server):
    """The same files over HTTP: a 4xx problem+json each, never a 500; the service stays up."""
    rng = np.random.default_rng(7)
    cases = list(BOMBS.values()) + list(FOUND.values())
    for file_type, content in SEEDS.values():
        for _ in range(3):
            data = bytearray(content)
            for pos in rng.integers(0, len(data), 8):
                data[pos] = rng.integers(0, 256)
            cases.append((file_type, bytes(data[: rng.integers(1, len(data) + 1)])))
    with shared_server.client() as c:
        for file_type, content in cases:
            r = upload(c, content, f"hostile.{file_type}")
            assert r.status_code in (201, 413, 415, 422), (file_type, r.status_code, r.text)
            if r.status_code != 201:
                assert r.headers["content-type"].startswith(PROBLEM_JSON)
        assert c.get("/healthz").status_code == 200
    TRIED["count"] += len(cases)


def test_report_inputs_tried():
    print(f"hostile inputs tried in this run: {TRIED['count']}")
