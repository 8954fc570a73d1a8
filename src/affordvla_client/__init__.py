"""affordvla_client: the policy-server protocol and a tiny client (numpy, msgpack, websockets only).

A sim worker or a real robot imports this and nothing else of affordvla::

    from affordvla_client import PolicyClient
    with PolicyClient("ws://127.0.0.1:8000") as policy:
        print(policy.metadata["views"], policy.metadata["action_dim"])
        reply = policy.infer({"images": {"primary": rgb, "wrist": rgb2}, "state": state,
                              "instruction": "pick up the red cube"})
        actions = reply["actions"]        # [chunk, action_dim] float32, env units
"""
from .client import PolicyClient, PolicyError
from .protocol import PROTOCOL_VERSION, ProtocolError, pack, unpack

__all__ = ["PROTOCOL_VERSION", "PolicyClient", "PolicyError", "ProtocolError", "pack", "unpack"]
