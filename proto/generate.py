"""Generate the committed protobuf/gRPC stubs of the client package from proto/w2vla/v1/policy.proto.

    python proto/generate.py           # regenerate client/w2vla_client/proto/w2vla/v1/*_pb2*.py(i)
    python proto/generate.py --check   # exit 1 when the committed stubs differ from a fresh generation

The -I mapping puts the import path under the package (`w2vla_client.proto.w2vla.v1.policy_pb2`), so the
generated imports are correct without post-processing (reference/aesthetics.md §5).
"""

from __future__ import annotations

import argparse
import filecmp
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTO = "w2vla/v1/policy.proto"
OUT_PKG = Path("w2vla_client/proto")
GENERATED = ("policy_pb2.py", "policy_pb2_grpc.py", "policy_pb2.pyi")


def generate(out_root: Path) -> Path:
    import grpc_tools
    from grpc_tools import protoc

    include = Path(grpc_tools.__file__).parent / "_proto"
    args = ["protoc", f"-I{OUT_PKG}={ROOT / 'proto'}", f"-I{include}", f"--python_out={out_root}",
            f"--grpc_python_out={out_root}", f"--pyi_out={out_root}", str(ROOT / "proto" / PROTO)]
    if protoc.main(args) != 0:
        raise SystemExit(f"protoc failed: {' '.join(args)}")
    return out_root / OUT_PKG / "w2vla" / "v1"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="compare with the committed stubs instead of writing")
    args = ap.parse_args(argv)
    committed = ROOT / "client" / OUT_PKG / "w2vla" / "v1"
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp))
        if args.check:
            stale = [n for n in GENERATED if not (committed / n).is_file()
                     or not filecmp.cmp(fresh / n, committed / n, shallow=False)]
            if stale:
                print(f"stale stubs: {stale}; run `python proto/generate.py`", file=sys.stderr)
                return 1
            return 0
        committed.mkdir(parents=True, exist_ok=True)
        for n in GENERATED:
            shutil.copyfile(fresh / n, committed / n)
        for d in (committed, committed.parent, committed.parent.parent):
            (d / "__init__.py").touch()
    print(f"wrote {', '.join(GENERATED)} to {committed.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
