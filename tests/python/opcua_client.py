#!/usr/bin/env python3
"""An OPC UA client nobody on the product wrote: FreeOpcUa's `asyncua` from PyPI, against
hmi-bridge's OPC UA server (tests/tests/opcua.rs starts the bridge and a fake controller
and runs this script).

Checks, each failing the script with a message naming what went wrong:
  trust     an unknown client certificate is refused and lands in the server's
            rejected/ store; after an administrator moves it to trusted/, it connects
  browse    Objects/Machines/<id> with Identification, Process, Status, Diagnostics and
            the four methods
  units     Thrust carries EngineeringUnits (newton, UNECE "NEW") and EURange [0, P_max]
  subscribe a 50 ms subscription delivers changes; an absolute deadband thins them
  events    Resume and Hold over OPC UA raise "safe state left" / "entered" events
  methods   anonymous and viewer calls are refused (Bad_UserAccessDenied), the operator's
            are applied; wrong password refused; writes refused
  fuzz      a bounded fuzz of method arguments: only Bad_* status codes
  none      (--none) the None endpoint reads anonymously and refuses writes and
            user names; without --none no None endpoint is offered
Prints one JSON line of results (counts and read latencies) on success.
"""

import argparse
import asyncio
import json
import math
import random
import shutil
import socket
import statistics
import sys
import time
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto.cert_gen import setup_self_signed_certificate
from asyncua.crypto.security_policies import (
    SecurityPolicyAes256Sha256RsaPss,
    SecurityPolicyBasic256Sha256,
)
from cryptography.x509.oid import ExtendedKeyUsageOID

NS_URI = "urn:shield-plc:thrust"
APP_URI = "urn:shield-plc:test-scada-client"


def fail(msg):
    print(f"opcua_client: FAIL: {msg}", file=sys.stderr)
    sys.exit(1)


def check(cond, msg):
    if not cond:
        fail(msg)


class Handler:
    def __init__(self):
        self.changes = {}
        self.events = []

    def datachange_notification(self, node, val, data):
        self.changes.setdefault(node.nodeid.to_string(), []).append(val)

    def event_notification(self, event):
        self.events.append((event.Message.Text, event.Severity))


async def make_cert(work: Path):
    key, cert = work / "client-key.pem", work / "client-cert.der"
    await setup_self_signed_certificate(
        key,
        cert,
        APP_URI,
        socket.gethostname(),
        [ExtendedKeyUsageOID.CLIENT_AUTH],
        {"countryName": "DE", "organizationName": "test SCADA", "commonName": "test-scada"},
    )
    return cert, key


def client(url, cert, key, user=None, password=None, policy=SecurityPolicyBasic256Sha256):
    c = Client(url, timeout=10)
    c.application_uri = APP_URI
    c.secure_channel_timeout = 60_000
    c.session_timeout = 60_000
    if user is not None:
        c.set_user(user)
        c.set_password(password)
    return c, policy, cert, key


async def connect(spec):
    c, policy, cert, key = spec
    await c.set_security(
        policy, certificate=str(cert), private_key=str(key), mode=ua.MessageSecurityMode.SignAndEncrypt
    )
    await c.connect()
    return c


async def expect_bad(coro, what, allowed=None):
    """Awaits `coro`, which must fail with a Bad_* status (one of `allowed` if given)."""
    try:
        r = await coro
    except ua.UaStatusCodeError as e:
        name = ua.StatusCode(e.code).name
        check(name.startswith("Bad"), f"{what}: status {name} is not Bad_*")
        if allowed is not None:
            check(name in allowed, f"{what}: {name}, expected one of {allowed}")
        return name
    except ua.UaStatusCodeErrors as e:  # pragma: no cover - older asyncua
        return str(e)
    fail(f"{what}: succeeded with {r!r}, expected a Bad_* status")


async def machine_of(c, machine_id):
    idx = await c.get_namespace_index(NS_URI)
    machines = await c.nodes.objects.get_child([f"{idx}:Machines"])
    machine = await machines.get_child([f"{idx}:{machine_id}"])
    return idx, machine


async def wait_for(pred, seconds, what):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if pred():
            return
        await asyncio.sleep(0.02)
    fail(f"timed out after {seconds} s waiting for {what}")


async def run(a):
    work = Path(a.work)
    pki = Path(a.pki)
    cert, key = await make_cert(work)
    out = {}

    # --- trust: refused until an administrator moves the certificate to trusted/
    try:
        c = await connect(client(a.url, cert, key))
        await c.disconnect()
        fail("an untrusted client certificate was accepted")
    except (ua.UaError, OSError, asyncio.TimeoutError, TimeoutError) as e:
        out["untrusted_refused"] = type(e).__name__
    rejected = sorted((pki / "rejected").glob("*.der"))
    check(rejected, f"no certificate in {pki / 'rejected'} after the refused connection")
    for f in rejected:
        shutil.move(str(f), str(pki / "trusted" / f.name))

    # --- endpoints offered
    probe = Client(a.url, timeout=10)
    eps = await probe.connect_and_get_server_endpoints()
    offered = sorted({(e.SecurityPolicyUri.split("#")[-1], e.SecurityMode.name) for e in eps})
    out["endpoints"] = [f"{p}/{m}" for p, m in offered]
    check(("Basic256Sha256", "SignAndEncrypt") in offered, f"no Basic256Sha256 endpoint: {offered}")
    check(("Aes256_Sha256_RsaPss", "SignAndEncrypt") in offered, f"no Aes256_Sha256_RsaPss endpoint: {offered}")
    has_none = ("None", "None_") in offered or any(p == "None" for p, _ in offered)
    check(has_none == a.none, f"None endpoint offered = {has_none}, expected {a.none}: {offered}")

    # --- anonymous, encrypted: browse, units, subscriptions, reads
    c = await connect(client(a.url, cert, key))
    try:
        idx, machine = await machine_of(c, a.machine)
        names = sorted([(await n.read_browse_name()).Name for n in await machine.get_children()])
        for want in ["Acknowledge", "Diagnostics", "Hold", "Identification", "Process", "Resume", "SetVelocity", "Status"]:
            check(want in names, f"machine has no {want}: {names}")
        ident = await machine.get_child([f"{idx}:Identification"])
        model = await (await ident.get_child([f"{idx}:Model"])).read_value()
        serial = await (await ident.get_child([f"{idx}:SerialNumber"])).read_value()
        check(model == a.model and serial == a.serial, f"identification {model!r}/{serial!r}")
        process = await machine.get_child([f"{idx}:Process"])
        thrust = await process.get_child([f"{idx}:Thrust"])
        eu = await (await thrust.get_child(["0:EngineeringUnits"])).read_value()
        check(eu.DisplayName.Text == "N" and eu.UnitId == 0x4E4557, f"thrust unit {eu}")
        rng = await (await thrust.get_child(["0:EURange"])).read_value()
        check(rng.Low == 0.0 and abs(rng.High - a.p_max) < 1e-6, f"thrust range {rng}")
        velocity = await process.get_child([f"{idx}:Velocity"])
        veu = await (await velocity.get_child(["0:EngineeringUnits"])).read_value()
        check(veu.DisplayName.Text == "m/s", f"velocity unit {veu}")
        dv = await thrust.read_data_value()
        check(dv.StatusCode.is_good(), f"thrust status {dv.StatusCode}")
        check(abs(dv.Value.Value - 1.2e7) < 1.0, f"thrust {dv.Value.Value}, the fake controller sends 1.2e7")
        diag = await machine.get_child([f"{idx}:Diagnostics"])
        cycles = await diag.get_child([f"{idx}:Cycles"])
        status = await machine.get_child([f"{idx}:Status"])
        faults = await (await status.get_child([f"{idx}:ActiveFaults"])).read_value()
        check(isinstance(faults, list), f"ActiveFaults is not an array: {faults!r}")

        h = Handler()
        sub = await c.create_subscription(50, h)
        await sub.subscribe_data_change(cycles, sampling_interval=50)
        await sub.subscribe_data_change(thrust, sampling_interval=50)
        hd = Handler()
        subd = await c.create_subscription(50, hd)
        await subd.deadband_monitor(cycles, 1000.0, 1)
        # reads while both subscriptions run
        lat = []
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            t0 = time.perf_counter()
            await thrust.read_value()
            lat.append((time.perf_counter() - t0) * 1e3)
            await asyncio.sleep(0.01)
        key_c = cycles.nodeid.to_string()
        n_all = len(h.changes.get(key_c, []))
        n_db = len(hd.changes.get(key_c, []))
        out["subscription_changes_3s"] = n_all
        out["deadband_changes_3s"] = n_db
        check(n_all >= 30, f"{n_all} changes of Cycles in 3 s at 50 ms (expected ~60)")
        check(1 <= n_db <= max(6, n_all // 5), f"deadband 1000 gave {n_db} changes vs {n_all} without")
        vals = h.changes[key_c]
        check(all(b > a_ for a_, b in zip(vals, vals[1:])), "Cycles went backwards in the subscription")
        lat.sort()
        out["read_ms_p50"] = round(statistics.median(lat), 3)
        out["read_ms_p99"] = round(lat[min(len(lat) - 1, int(0.99 * len(lat)))], 3)
        out["reads"] = len(lat)

        # anonymous may not call, nor write
        for m in ["Hold", "Resume", "Acknowledge"]:
            await expect_bad(machine.call_method(f"{idx}:{m}"), f"anonymous {m}", ["BadUserAccessDenied"])
        await expect_bad(
            machine.call_method(f"{idx}:SetVelocity", ua.Variant(0.001, ua.VariantType.Double)),
            "anonymous SetVelocity",
            ["BadUserAccessDenied"],
        )
        await expect_bad(
            thrust.write_value(ua.DataValue(ua.Variant(1.0, ua.VariantType.Double))),
            "anonymous write",
            ["BadNotWritable", "BadUserAccessDenied", "BadWriteNotSupported"],
        )
        await sub.delete()
        await subd.delete()
    finally:
        await c.disconnect()

    # --- wrong password
    try:
        c = await connect(client(a.url, cert, key, a.operator, a.operator_password + "x"))
        await c.disconnect()
        fail("a wrong password was accepted")
    except (ua.UaError, OSError) as e:
        out["wrong_password"] = type(e).__name__

    # --- viewer: may read, not call
    c = await connect(client(a.url, cert, key, a.viewer, a.viewer_password, SecurityPolicyAes256Sha256RsaPss))
    try:
        idx, machine = await machine_of(c, a.machine)
        for m in ["Hold", "Resume", "Acknowledge"]:
            await expect_bad(machine.call_method(f"{idx}:{m}"), f"viewer {m}", ["BadUserAccessDenied"])
        await expect_bad(
            machine.call_method(f"{idx}:SetVelocity", ua.Variant(0.001, ua.VariantType.Double)),
            "viewer SetVelocity",
            ["BadUserAccessDenied"],
        )
        hold = await machine.get_child([f"{idx}:Hold"])
        ux = (await hold.read_attribute(ua.AttributeIds.UserExecutable)).Value.Value
        check(ux is False, f"Hold is UserExecutable={ux} for a viewer")
    finally:
        await c.disconnect()

    # --- operator: each method applied, events on the safe-state changes
    c = await connect(client(a.url, cert, key, a.operator, a.operator_password))
    try:
        idx, machine = await machine_of(c, a.machine)
        hold = await machine.get_child([f"{idx}:Hold"])
        ux = (await hold.read_attribute(ua.AttributeIds.UserExecutable)).Value.Value
        check(ux is True, f"Hold is UserExecutable={ux} for an operator")
        h = Handler()
        sub = await c.create_subscription(50, h)
        await sub.subscribe_events(c.nodes.server)
        await asyncio.sleep(0.3)
        r = await machine.call_method(f"{idx}:Resume")
        check(r[1] == "ok", f"Resume answered {r}")
        await wait_for(lambda: any("left" in m for m, _ in h.events), 5, "the safe-state-left event")
        await asyncio.sleep(0.2)
        r = await machine.call_method(f"{idx}:SetVelocity", ua.Variant(0.002, ua.VariantType.Double))
        check(r[1] == "ok" and abs(r[2] - 0.002) < 1e-12, f"SetVelocity answered {r}")
        r = await machine.call_method(f"{idx}:Hold")
        check(r[1] == "ok", f"Hold answered {r}")
        await wait_for(lambda: any("entered" in m for m, _ in h.events), 5, "the safe-state-entered event")
        entered = [(m, s) for m, s in h.events if "entered" in m]
        check("operator hold" in entered[0][0] and entered[0][1] >= 700, f"entry event {entered[0]}")
        r = await machine.call_method(f"{idx}:Acknowledge")
        check(r[1] == "ok", f"Acknowledge answered {r}")
        out["events"] = [m for m, _ in h.events]
        await asyncio.sleep(1.2)  # a fresh rate-limit bucket for the checks below

        # the bridge's own checks, as for POST /api/command
        await expect_bad(
            machine.call_method(f"{idx}:SetVelocity", ua.Variant(0.01, ua.VariantType.Double)),
            "SetVelocity above V_max",
            ["BadOutOfRange"],
        )
        await expect_bad(
            machine.call_method(f"{idx}:SetVelocity", ua.Variant(math.nan, ua.VariantType.Double)),
            "SetVelocity NaN",
            ["BadOutOfRange"],
        )
        await expect_bad(
            machine.call_method(f"{idx}:SetVelocity", ua.Variant("0.002", ua.VariantType.String)),
            "SetVelocity as a string",
            ["BadTypeMismatch", "BadInvalidArgument"],
        )
        await expect_bad(machine.call_method(f"{idx}:SetVelocity"), "SetVelocity without a value")
        await expect_bad(
            machine.call_method(f"{idx}:Hold", ua.Variant(1.0, ua.VariantType.Double)),
            "Hold with an argument",
            ["BadTooManyArguments"],
        )
        await expect_bad(
            (await (await machine.get_child([f"{idx}:Process"])).get_child([f"{idx}:Thrust"])).write_value(
                ua.DataValue(ua.Variant(1.0, ua.VariantType.Double))
            ),
            "operator write",
            ["BadNotWritable", "BadUserAccessDenied", "BadWriteNotSupported"],
        )

        # bounded fuzz: never a Good status for a bad argument, never a crash
        rng = random.Random(a.seed)
        bad_values = [
            ua.Variant(math.nan, ua.VariantType.Double),
            ua.Variant(math.inf, ua.VariantType.Double),
            ua.Variant(-math.inf, ua.VariantType.Double),
            ua.Variant(1e308, ua.VariantType.Double),
            ua.Variant(-1e-300, ua.VariantType.Double),
            ua.Variant(-0.001, ua.VariantType.Double),
            ua.Variant(0.0050000001, ua.VariantType.Double),
            ua.Variant(3.0, ua.VariantType.Float),
            ua.Variant(1, ua.VariantType.Int32),
            ua.Variant(2**63 - 1, ua.VariantType.Int64),
            ua.Variant(True, ua.VariantType.Boolean),
            ua.Variant("x" * 5000, ua.VariantType.String),
            ua.Variant(b"\x00\xff" * 100, ua.VariantType.ByteString),
            ua.Variant([0.001, 0.002], ua.VariantType.Double),
            ua.Variant(None, ua.VariantType.Null),
        ]
        statuses = {}
        for i in range(a.fuzz):
            method = rng.choice(["SetVelocity", "SetVelocity", "SetVelocity", "Hold", "Resume", "Acknowledge"])
            if method == "SetVelocity":
                args = [rng.choice(bad_values) for _ in range(rng.choice([1, 1, 1, 2, 3]))]
            else:
                args = [rng.choice(bad_values) for _ in range(rng.randint(1, 3))]
            name = await expect_bad(machine.call_method(f"{idx}:{method}", *args), f"fuzz {i}: {method}{args!r:.200}")
            statuses[name] = statuses.get(name, 0) + 1
            await asyncio.sleep(0.11)  # under the bridge's 10 commands/s: the checks are reached
        out["fuzz_statuses"] = statuses
        # the server still answers
        check((await machine.read_browse_name()).Name == a.machine, "server unresponsive after the fuzz")
        await sub.delete()
    finally:
        await c.disconnect()

    # --- the None endpoint: anonymous reads only
    if a.none:
        c = Client(a.url, timeout=10)
        await c.connect()
        try:
            idx, machine = await machine_of(c, a.machine)
            thrust = await (await machine.get_child([f"{idx}:Process"])).get_child([f"{idx}:Thrust"])
            check(abs(await thrust.read_value() - 1.2e7) < 1.0, "None endpoint read")
            await expect_bad(
                thrust.write_value(ua.DataValue(ua.Variant(0.0, ua.VariantType.Double))),
                "None-security write",
                ["BadNotWritable", "BadUserAccessDenied", "BadWriteNotSupported"],
            )
            await expect_bad(machine.call_method(f"{idx}:Hold"), "None-security Hold", ["BadUserAccessDenied"])
        finally:
            await c.disconnect()
        c = Client(a.url, timeout=10)
        c.set_user(a.operator)
        c.set_password(a.operator_password)
        try:
            await c.connect()
            await c.disconnect()
            fail("a user name was accepted on the None endpoint")
        except (ua.UaError, OSError) as e:
            out["none_user_refused"] = type(e).__name__

    print(json.dumps(out))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--url", required=True)
    p.add_argument("--pki", required=True, help="the server's PKI directory (to trust the client)")
    p.add_argument("--work", required=True)
    p.add_argument("--machine", required=True)
    p.add_argument("--model", default="")
    p.add_argument("--serial", default="")
    p.add_argument("--p-max", type=float, required=True)
    p.add_argument("--operator", required=True)
    p.add_argument("--operator-password", required=True)
    p.add_argument("--viewer", required=True)
    p.add_argument("--viewer-password", required=True)
    p.add_argument("--none", action="store_true", help="the None endpoint is enabled")
    p.add_argument("--fuzz", type=int, default=150)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    asyncio.run(run(a))


if __name__ == "__main__":
    main()
