"""Regenerates gordon_client/proto/ from ../proto (run after editing the .proto).

The generated modules are committed so that ``pip install -e client-py`` needs no protoc;
tests/test_tooling.py::test_committed_grpc_stubs_are_up_to_date fails when they drift from
the .proto.
"""

from __future__ import annotations

import pathlib
import sys
import tempfile

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]
PROTO_ROOT = ROOT / "proto"
PROTOS = ("reward", "admin")
OUT = ROOT / "client-py" / "gordon_client" / "proto"


def generate(out_dir: pathlib.Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        files = [f"gordon/v1/{p}.proto" for p in PROTOS]
        rc = protoc.main(["protoc", f"-I{PROTO_ROOT}", f"--python_out={tmp}", f"--pyi_out={tmp}", f"--grpc_python_out={tmp}", *files])
        if rc != 0:
            sys.exit(f"protoc failed ({rc})")
        gen = pathlib.Path(tmp) / "gordon" / "v1"
        out_dir.mkdir(parents=True, exist_ok=True)
        for p in PROTOS:
            for name in (f"{p}_pb2.py", f"{p}_pb2.pyi", f"{p}_pb2_grpc.py"):
                text = (gen / name).read_text()
                # grpc_tools writes absolute imports rooted at the proto path; make them package-relative.
                text = text.replace(f"from gordon.v1 import {p}_pb2 as", f"from . import {p}_pb2 as")
                (out_dir / name).write_text(text)


if __name__ == "__main__":
    generate(pathlib.Path(sys.argv[1]) if len(sys.argv) > 1 else OUT)
