"""Build hook: generates the gRPC stubs from proto/vla/v1/policy.proto into the build tree.

The stubs are never committed and never edited: build_py runs grpc_tools.protoc on the
repository's proto (or $VLA_PROTO_DIR/vla/v1/policy.proto) and writes
vla_client/_gen/policy_pb2{,_grpc}.py(+.pyi) into build_lib, so the wheel carries them.
The proto is mapped to the virtual path vla_client/_gen/policy.proto, so the generated
imports are `from vla_client._gen import policy_pb2`; the protobuf package (vla.v1) and the
service name (vla.v1.PolicyService) are the proto's own.
"""
import os
import pathlib

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = pathlib.Path(__file__).resolve().parent


def _proto_file() -> pathlib.Path:
    root = os.environ.get("VLA_PROTO_DIR") or str(HERE.parent.parent / "proto")
    path = pathlib.Path(root) / "vla" / "v1" / "policy.proto"
    if not path.is_file():
        raise RuntimeError(f"vla-client: {path} not found (set VLA_PROTO_DIR to the proto/ dir)")
    return path


class BuildPyWithStubs(build_py):
    def run(self) -> None:
        super().run()
        from grpc_tools import protoc  # build requirement
        import grpc_tools

        proto = _proto_file()
        out = pathlib.Path(self.build_lib)
        gen = out / "vla_client" / "_gen"
        gen.mkdir(parents=True, exist_ok=True)
        well_known = pathlib.Path(grpc_tools.__file__).parent / "_proto"
        args = [
            "grpc_tools.protoc",
            f"-I{well_known}",
            f"-Ivla_client/_gen={proto.parent}",
            f"--python_out={out}",
            f"--pyi_out={out}",
            f"--grpc_python_out={out}",
            "vla_client/_gen/policy.proto",
        ]
        if protoc.main(args) != 0:
            raise RuntimeError(f"vla-client: protoc failed on {proto}")
        (gen / "__init__.py").write_text(f'"""Generated from {proto.name}; do not edit."""\n')


setup(cmdclass={"build_py": BuildPyWithStubs})
