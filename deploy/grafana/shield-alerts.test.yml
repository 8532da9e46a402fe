# Unit tests of shield-alerts.yml: promtool test rules deploy/grafana/shield-alerts.test.yml
#
# Each alert is checked in both directions: it fires for the machine whose
# series break the rule, and at the same time not for a healthy one (an
# alert test lists every firing alert of that name, so a missing machine
# means it did not fire), nor before its `for:` has passed.
rule_files:
  - shield-alerts.yml

evaluation_interval: 15s

tests:
  # ShieldSafeState: m1 trips on a barrier escape at 30 s; m2 is held by the
  # operator (deliberate, not alerted); m3 runs normally.
  - interval: 15s
    input_series:
      - series: 'shield_safe_state{job="shield-hmi-bridge",instance="m1"}'
        values: '0 0 1x20'
      - series: 'shield_safe_reason{job="shield-hmi-bridge",instance="m1",reason="none"}'
        values: '1 1 0x20'
      - series: 'shield_safe_reason{job="shield-hmi-bridge",instance="m1",reason="barrier escape |eta2| >= kb2"}'
        values: '0 0 1x20'
      - series: 'shield_safe_state{job="shield-hmi-bridge",instance="m2"}'
        values: '1x22'
      - series: 'shield_safe_reason{job="shield-hmi-bridge",instance="m2",reason="none"}'
        values: '0x22'
      - series: 'shield_safe_reason{job="shield-hmi-bridge",instance="m2",reason="operator hold"}'
        values: '1x22'
      - series: 'shield_safe_state{job="shield-hmi-bridge",instance="m3"}'
        values: '0x22'
      - series: 'shield_safe_reason{job="shield-hmi-bridge",instance="m3",reason="none"}'
        values: '1x22'
      - series: 'shield_safe_reason{job="shield-hmi-bridge",instance="m3",reason="barrier escape |eta2| >= kb2"}'
        values: '0x22'
    alert_rule_test:
      - eval_time: 15s
        alertname: ShieldSafeState
        exp_alerts: []
      # Safe since 30 s: pending, not yet 15 s.
      - eval_time: 30s
        alertname: ShieldSafeState
        exp_alerts: []
      - eval_time: 1m
        alertname: ShieldSafeState
        exp_alerts:
          - exp_labels:
              severity: critical
              job: shield-hmi-bridge
              instance: m1
              reason: "barrier escape |eta2| >= kb2"
            exp_annotations:
              summary: "Shield thrust in safe state on m1: barrier escape |eta2| >= kb2"
              description: >-
                The controller on m1 has been in its safe state for more than 15 s;
                the primary reason is "barrier escape |eta2| >= kb2". The advance has
                stopped. Find the cause in the HMI's alarm list and in `journalctl -u
                rt-controller`. Data faults (stale, out-of-range or non-finite
                measurements, gap storm, plant lost) clear by themselves after good
                samples return; law faults (barrier escape, non-finite law output,
                overrun budget) and an inconsistent measurement stay latched: fix the
                cause, then ACKNOWLEDGE and RESUME on the HMI.

  # ShieldFaultActive: a stale measurement on m1 from 15 s; on m2 only the
  # operator's hold is in the fault set; m3 has the stale fault for 15 s only.
  - interval: 15s
    input_series:
      - series: 'shield_fault_active{job="shield-hmi-bridge",instance="m1",reason="stale measurement"}'
        values: '0 1x20'
      - series: 'shield_fault_active{job="shield-hmi-bridge",instance="m1",reason="operator hold"}'
        values: '0x20'
      - series: 'shield_fault_active{job="shield-hmi-bridge",instance="m2",reason="stale measurement"}'
        values: '0x20'
      - series: 'shield_fault_active{job="shield-hmi-bridge",instance="m2",reason="operator hold"}'
        values: '1x20'
      - series: 'shield_fault_active{job="shield-hmi-bridge",instance="m3",reason="stale measurement"}'
        values: '0 1 0x20'
    alert_rule_test:
      - eval_time: 30s
        alertname: ShieldFaultActive
        exp_alerts: []
      - eval_time: 1m
        alertname: ShieldFaultActive
        exp_alerts:
          - exp_labels:
              severity: warning
              job: shield-hmi-bridge
              instance: m1
              reason: stale measurement
            exp_annotations:
              summary: "Shield fault active on m1: stale measurement"
              description: >-
                The fault "stale measurement" has been in the controller's active
                fault set on m1 for more than 30 s, so the controller stays in (or
                returns to) the safe state and a RESUME is refused until it clears.
                Sensor and link faults point at the plant side (sensor wiring, the
                plant adapter or emulator, its heartbeat); a barrier escape or overrun
                budget at the law or the host. See `journalctl -u rt-controller` for
                the values that tripped it.

  # ShieldOverrunBudget: 1000 cycles/s on both; m1 overruns 2 per 1000
  # cycles, m2 0.6 per 1000 (within the budget of 1 per 1000).
  - interval: 15s
    input_series:
      - series: 'shield_cycles_total{job="shield-hmi-bridge",instance="m1"}'
        values: '0+15000x40'
      - series: 'shield_cycle_overruns_total{job="shield-hmi-bridge",instance="m1"}'
        values: '0+30x40'
      - series: 'shield_cycles_total{job="shield-hmi-bridge",instance="m2"}'
        values: '0+15000x40'
      - series: 'shield_cycle_overruns_total{job="shield-hmi-bridge",instance="m2"}'
        values: '0+9x40'
    alert_rule_test:
      # Above the budget since 15 s, but not yet for 2 minutes.
      - eval_time: 1m
        alertname: ShieldOverrunBudget
        exp_alerts: []
      - eval_time: 5m
        alertname: ShieldOverrunBudget
        exp_alerts:
          - exp_labels:
              severity: warning
              job: shield-hmi-bridge
              instance: m1
            exp_annotations:
              summary: "Shield controller overruns above budget on m1"
              description: >-
                0.2% of the controller's cycles on m1 finished after the next deadline
                over the last 5 minutes (budget: 1 per 1000 cycles, 0.1 %). The
                controller itself trips at 50 in 1000. Check the host: another process
                on the RT CPU (isolcpus, CPUAffinity=), interrupts on it, frequency
                scaling or C-states, a missing SCHED_FIFO (shield_rt_privilege); see
                deploy/README.md "Host tuning".

  # ShieldControllerDisconnected: m1 loses telemetry at 30 s, m2 stays
  # connected, m3 is disconnected for 15 s only.
  - interval: 15s
    input_series:
      - series: 'shield_controller_connected{job="shield-hmi-bridge",instance="m1"}'
        values: '1 1 0x20'
      - series: 'shield_controller_connected{job="shield-hmi-bridge",instance="m2"}'
        values: '1x22'
      - series: 'shield_controller_connected{job="shield-hmi-bridge",instance="m3"}'
        values: '1 1 0 1x20'
    alert_rule_test:
      - eval_time: 45s
        alertname: ShieldControllerDisconnected
        exp_alerts: []
      - eval_time: 2m
        alertname: ShieldControllerDisconnected
        exp_alerts:
          - exp_labels:
              severity: critical
              job: shield-hmi-bridge
              instance: m1
            exp_annotations:
              summary: "No controller telemetry at the HMI bridge on m1"
              description: >-
                hmi-bridge on m1 has received no telemetry from rt-controller for more
                than 30 s: the HMI shows NO DATA and every shield_* series of the
                controller is stale. Check `systemctl status rt-controller` (stopped,
                restarting, failed preflight) and that both run with the same
                SHIELD_IPC_PREFIX and SHIELD_IPC_ROOT_DIR. The controller may still be
                running the machine: do not assume the thrust is off.

  # ShieldBridgeDown, scrape failing: m1's scrape fails from 30 s, m2's works.
  - interval: 15s
    input_series:
      - series: 'up{job="shield-hmi-bridge",instance="m1"}'
        values: '1 1 0x20'
      - series: 'up{job="shield-hmi-bridge",instance="m2"}'
        values: '1x22'
    alert_rule_test:
      - eval_time: 1m
        alertname: ShieldBridgeDown
        exp_alerts: []
      - eval_time: 2m
        alertname: ShieldBridgeDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: shield-hmi-bridge
              instance: m1
            exp_annotations:
              summary: "HMI bridge m1 not scraped"
              description: >-
                Prometheus has not scraped hmi-bridge's /metrics (job
                shield-hmi-bridge, m1) for more than 1 minute, or has no such target:
                nothing on the dashboard and no other shield alert is current. Check
                `systemctl status hmi-bridge`, the listen address ([hmi] listen,
                default 127.0.0.1:8080) and the network path from Prometheus.

  # ShieldBridgeDown, no target: the job is not in the scrape configuration.
  - interval: 15s
    input_series:
      - series: 'up{job="node",instance="m1"}'
        values: '1x20'
    alert_rule_test:
      - eval_time: 45s
        alertname: ShieldBridgeDown
        exp_alerts: []
      - eval_time: 2m
        alertname: ShieldBridgeDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: shield-hmi-bridge
            exp_annotations:
              summary: "HMI bridge not scraped"
              description: >-
                Prometheus has not scraped hmi-bridge's /metrics (job
                shield-hmi-bridge) for more than 1 minute, or has no such target:
                nothing on the dashboard and no other shield alert is current. Check
                `systemctl status hmi-bridge`, the listen address ([hmi] listen,
                default 127.0.0.1:8080) and the network path from Prometheus.

  # ShieldWakeLatencyP99: 1000 cycles/s each. m1: 95 % of the wake-ups
  # within 500 us, the rest within 1 ms (p99 about 0.9 ms); m2: 99.5 % within
  # 100 us (p99 below 100 us). Only some of the exporter's buckets are
  # needed for the quantile.
  - interval: 15s
    input_series:
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m1",le="0.0001"}'
        values: '0+12000x60'
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m1",le="0.0005"}'
        values: '0+14250x60'
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m1",le="0.001"}'
        values: '0+15000x60'
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m1",le="+Inf"}'
        values: '0+15000x60'
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m2",le="0.0001"}'
        values: '0+14925x60'
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m2",le="0.0005"}'
        values: '0+15000x60'
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m2",le="0.001"}'
        values: '0+15000x60'
      - series: 'shield_cycle_wake_latency_seconds_bucket{job="shield-hmi-bridge",instance="m2",le="+Inf"}'
        values: '0+15000x60'
    alert_rule_test:
      # Above 500 us since 15 s, but not yet for 5 minutes.
      - eval_time: 3m
        alertname: ShieldWakeLatencyP99
        exp_alerts: []
      - eval_time: 10m
        alertname: ShieldWakeLatencyP99
        exp_alerts:
          - exp_labels:
              severity: warning
              job: shield-hmi-bridge
              instance: m1
            exp_annotations:
              summary: "Shield controller wake-up latency p99 900us on m1"
              description: >-
                The 99th percentile of the controller's wake-up latency on m1 has been
                above 500 us (half the 1 ms period) for more than 5 minutes. Late
                wake-ups lead to overruns and skipped cycles and, beyond the overrun
                budget, to a safe state. Check the host tuning (deploy/README.md "Host
                tuning": PREEMPT_RT kernel, isolated RT CPU, interrupts, C-states) and
                the RT privileges the controller obtained (shield_rt_privilege, the
                HMI's RT flags).

  # ShieldBarrierMargin: m1 at 0.9 from 15 s, m2 at 0.5, m3 at 0.95 for
  # 30 s only.
  - interval: 15s
    input_series:
      - series: 'shield_barrier_ratio{job="shield-hmi-bridge",instance="m1"}'
        values: '0.5 0.9x20'
      - series: 'shield_barrier_ratio{job="shield-hmi-bridge",instance="m2"}'
        values: '0.5x20'
      - series: 'shield_barrier_ratio{job="shield-hmi-bridge",instance="m3"}'
        values: '0.5 0.95 0.95 0.5x20'
    alert_rule_test:
      - eval_time: 45s
        alertname: ShieldBarrierMargin
        exp_alerts: []
      - eval_time: 2m
        alertname: ShieldBarrierMargin
        exp_alerts:
          - exp_labels:
              severity: warning
              job: shield-hmi-bridge
              instance: m1
            exp_annotations:
              summary: "Shield barrier ratio 0.90 on m1"
              description: >-
                The barrier ratio |eta2|/kb2 on m1 has been above 0.8 for more than 1
                minute; at 1 the controller trips to the safe state (barrier escape).
                The ground load is changing faster than the law follows, or the
                setpoint is too high for it: lower the velocity setpoint and compare
                the load estimate with P_max on the dashboard.

  # ShieldRtPrivilegeMissing: m1 has no SCHED_FIFO, m2 has every measure.
  - interval: 1m
    input_series:
      - series: 'shield_rt_privilege{job="shield-hmi-bridge",instance="m1",privilege="fifo"}'
        values: '0x10'
      - series: 'shield_rt_privilege{job="shield-hmi-bridge",instance="m1",privilege="mlock"}'
        values: '1x10'
      - series: 'shield_rt_privilege{job="shield-hmi-bridge",instance="m2",privilege="fifo"}'
        values: '1x10'
      - series: 'shield_rt_privilege{job="shield-hmi-bridge",instance="m2",privilege="mlock"}'
        values: '1x10'
    alert_rule_test:
      - eval_time: 4m
        alertname: ShieldRtPrivilegeMissing
        exp_alerts: []
      - eval_time: 6m
        alertname: ShieldRtPrivilegeMissing
        exp_alerts:
          - exp_labels:
              severity: warning
              job: shield-hmi-bridge
              instance: m1
              privilege: fifo
            exp_annotations:
              summary: "Shield controller runs without fifo on m1"
              description: >-
                rt-controller on m1 started without the real-time measure "fifo", so
                its timing is degraded. The start-up lines in `journalctl -u
                rt-controller` say why; check the unit's LimitRTPRIO=/LimitMEMLOCK=,
                CPUAffinity= and the udev rule for /dev/cpu_dma_latency
                (deploy/README.md).

  # ShieldSchemaRejected: m1's bridge rejects samples from 1 min, m2's none.
  - interval: 15s
    input_series:
      - series: 'shield_hmi_telemetry_schema_rejected_total{job="shield-hmi-bridge",instance="m1"}'
        values: '0 0 0 0 0+1000x20'
      - series: 'shield_hmi_telemetry_schema_rejected_total{job="shield-hmi-bridge",instance="m2"}'
        values: '0x25'
    alert_rule_test:
      - eval_time: 1m
        alertname: ShieldSchemaRejected
        exp_alerts: []
      - eval_time: 3m
        alertname: ShieldSchemaRejected
        exp_alerts:
          - exp_labels:
              severity: warning
              job: shield-hmi-bridge
              instance: m1
            exp_annotations:
              summary: "HMI bridge on m1 rejects telemetry of another schema version"
              description: >-
                hmi-bridge on m1 ignored telemetry samples of a different schema
                version in the last 5 minutes: the bridge and the controller come from
                different releases. Install one release of the whole stack (the
                shield-plc package) and restart it.
