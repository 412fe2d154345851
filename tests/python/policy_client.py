"""A Python gRPC client of boxpush.v1.Policy that knows only the .proto file.

Generates the stubs with grpcio-tools into a temporary folder, connects (TLS with --ca, or
plain), calls GetPolicyInfo, then Act on zeros of the right size, then ActStream with three
such requests on one stream, and prints one JSON line.

Usage: python policy_client.py --proto proto/boxpush/v1/boxpush.proto --target localhost:PORT
           [--ca ca.pem] [--token T]
"""
import argparse
import importlib
import json
import os
import sys
import tempfile

import grpc
from grpc_tools import protoc


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--proto", required=True)
    p.add_argument("--target", required=True)
    p.add_argument("--ca")
    p.add_argument("--token")
    a = p.parse_args()
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(a.proto))))
    out = tempfile.mkdtemp()
    rel = os.path.relpath(os.path.abspath(a.proto), root)
    code = protoc.main(["protoc", f"-I{root}", f"--python_out={out}", f"--grpc_python_out={out}", rel])
    if code != 0:
        sys.exit(f"protoc failed with {code}")
    sys.path.insert(0, out)
    pb = importlib.import_module("boxpush.v1.boxpush_pb2")
    rpc = importlib.import_module("boxpush.v1.boxpush_pb2_grpc")
    if a.ca:
        creds = grpc.ssl_channel_credentials(root_certificates=open(a.ca, "rb").read())
        channel = grpc.secure_channel(a.target, creds)
    else:
        channel = grpc.insecure_channel(a.target)
    md = [("authorization", f"Bearer {a.token}")] if a.token else None
    stub = rpc.PolicyStub(channel)
    info = stub.GetPolicyInfo(pb.PolicyInfoRequest(), metadata=md, timeout=20)
    obs = [0.0] * (info.agents * info.obs_dim)
    r = stub.Act(pb.ActRequest(obs=obs, num_envs=1, deterministic=True), metadata=md, timeout=20)
    reqs = [pb.ActRequest(obs=obs, num_envs=1, deterministic=True) for _ in range(3)]
    streamed = [list(x.actions) for x in stub.ActStream(iter(reqs), metadata=md, timeout=20)]
    print(json.dumps({
        "scenario": info.scenario, "agents": info.agents, "obs_dim": info.obs_dim,
        "actions": list(r.actions), "policy_version": r.policy_version,
        "streamed_actions": streamed,
    }))


if __name__ == "__main__":
    main()
