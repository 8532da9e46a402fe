#!/usr/bin/env python3
"""A SCADA-like OPC UA load for the cycle A/B (tests/perf/edges_ab.sh): one encrypted
anonymous session with every variable of the machine subscribed at 50 ms (20 Hz), and a
read of the thrust every 50 ms, for --seconds. Prints the changes received and the read
round trips (p50/p99, ms) as one JSON line. The client certificate must be trusted
already (the script trusts it from the server's rejected/ store on first refusal)."""

import argparse
import asyncio
import json
import shutil
import socket
import statistics
import time
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography.x509.oid import ExtendedKeyUsageOID

APP_URI = "urn:shield-plc:load-client"


class Count:
    def __init__(self):
        self.n = 0

    def datachange_notification(self, node, val, data):
        self.n += 1


async def session(url, cert, key):
    c = Client(url, timeout=10)
    c.application_uri = APP_URI
    await c.set_security(
        SecurityPolicyBasic256Sha256, certificate=str(cert), private_key=str(key),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )
    await c.connect()
    return c


async def run(a):
    work, pki = Path(a.work), Path(a.pki)
    work.mkdir(parents=True, exist_ok=True)
    key, cert = work / "load-key.pem", work / "load-cert.der"
    await setup_self_signed_certificate(
        key, cert, APP_URI, socket.gethostname(), [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "load"}
    )
    try:
        c = await session(a.url, cert, key)
    except Exception:
        for f in (pki / "rejected").glob("*.der"):
            shutil.move(str(f), str(pki / "trusted" / f.name))
        c = await session(a.url, cert, key)
    try:
        idx = await c.get_namespace_index("urn:shield-plc:thrust")
        machine = await c.nodes.objects.get_child([f"{idx}:Machines", f"{idx}:{a.machine}"])
        nodes = []
        for group in ["Process", "Status", "Diagnostics"]:
            g = await machine.get_child([f"{idx}:{group}"])
            nodes += await g.get_children(refs=ua.ObjectIds.HasComponent)
        connected = await machine.get_child([f"{idx}:Status", f"{idx}:Connected"])
        end = time.monotonic() + 15
        while not await connected.read_value() and time.monotonic() < end:
            await asyncio.sleep(0.05)
        h = Count()
        sub = await c.create_subscription(50, h)
        await sub.subscribe_data_change(nodes, sampling_interval=50)
        thrust = await machine.get_child([f"{idx}:Process", f"{idx}:Thrust"])
        lat, not_good = [], 0
        end = time.monotonic() + a.seconds
        while time.monotonic() < end:
            t0 = time.perf_counter()
            dv = await thrust.read_data_value(raise_on_bad_status=False)
            lat.append((time.perf_counter() - t0) * 1e3)
            not_good += not dv.StatusCode.is_good()
            await asyncio.sleep(0.05)
        lat.sort()
        print(json.dumps({
            "items": len(nodes), "changes": h.n, "reads": len(lat), "reads_not_good": not_good,
            "read_ms_p50": round(statistics.median(lat), 3),
            "read_ms_p99": round(lat[min(len(lat) - 1, int(0.99 * len(lat)))], 3),
        }))
    finally:
        await c.disconnect()


p = argparse.ArgumentParser()
p.add_argument("--url", required=True)
p.add_argument("--pki", required=True)
p.add_argument("--work", required=True)
p.add_argument("--machine", default="shield-1")
p.add_argument("--seconds", type=float, default=20)
asyncio.run(run(p.parse_args()))
