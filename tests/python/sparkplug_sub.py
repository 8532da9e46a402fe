#!/usr/bin/env python3
"""An independent Sparkplug B subscriber for tests/tests/mqtt.rs: Eclipse Paho as the
MQTT client and the official sparkplug_b.proto (as compiled into pysparkplug) with
Google's protobuf runtime as the decoder. One JSON line per message on stdout.

usage: sparkplug_sub.py HOST PORT CLIENT_ID TOPIC [USER PASSWORD]

A persistent session (clean_session=False, QoS 1), so the broker keeps the messages for
this subscriber while it is away, including across a broker restart with persistence.
"""
import json
import sys
import time

import paho.mqtt.client as mqtt
from pysparkplug._protobuf import Payload

host, port, client_id, topic = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
VALUE_FIELDS = ("int_value", "long_value", "float_value", "double_value",
                "boolean_value", "string_value")


def out(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def value(m):
    which = m.WhichOneof("value")
    return getattr(m, which) if which in VALUE_FIELDS else None


def on_connect(client, userdata, flags, rc):
    out({"connected": rc, "session_present": bool(flags.get("session present"))})
    if rc == 0:
        client.subscribe(topic, qos=1)


def on_subscribe(client, userdata, mid, granted):
    out({"subscribed": list(granted)})


def on_message(client, userdata, msg):
    rx_wall = time.time()
    rx_mono_ns = time.monotonic_ns()
    p = Payload()
    p.ParseFromString(msg.payload)
    metrics = {}
    for m in p.metrics:
        unit = None
        if m.HasField("properties"):
            for k, v in zip(m.properties.keys, m.properties.values):
                if k == "engUnit":
                    unit = v.string_value
        v = value(m)
        if isinstance(v, float) and v != v:
            v = None
        metrics[m.name] = {"v": v, "t": m.datatype, "h": m.is_historical, "u": unit}
    out({
        "topic": msg.topic,
        "rx_wall": rx_wall,
        "rx_mono_ns": rx_mono_ns,
        "dup": bool(msg.dup),
        "seq": p.seq if p.HasField("seq") else None,
        "ts": p.timestamp,
        "metrics": metrics,
    })


c = mqtt.Client(client_id=client_id, clean_session=False)
if len(sys.argv) > 6:
    c.username_pw_set(sys.argv[5], sys.argv[6])
c.on_connect = on_connect
c.on_subscribe = on_subscribe
c.on_message = on_message
c.reconnect_delay_set(min_delay=0.1, max_delay=0.5)
c.connect_async(host, port, keepalive=10)
c.loop_forever(retry_first_connection=True)
