# Prometheus alerting rules over hmi-bridge's GET /metrics (shield_* series).
#
# Assumes the scrape job is named "shield-hmi-bridge" (deploy/grafana/README.md
# has the scrape config); change the job matcher in ShieldBridgeDown if yours
# differs. Every other rule keeps the target labels (job, instance and any label
# the scrape config adds, e.g. machine), so one rule file serves a fleet.
#
# Checked by: promtool check rules deploy/grafana/shield-alerts.yml
#             promtool test rules deploy/grafana/shield-alerts.test.yml
groups:
  - name: shield-thrust
    rules:
      # The controller put the thrust into its safe state (hold or ramp down).
      # The reason label is the primary reason (the earliest fault still
      # active). An operator HOLD and the service's own stop are deliberate
      # and not alerted here; a fault that appears during a hold is
      # (ShieldFaultActive).
      - alert: ShieldSafeState
        expr: |
          shield_safe_reason{reason!~"operator hold|service stopping"} == 1
            and ignoring (reason)
          shield_safe_state == 1
        for: 15s
        labels:
          severity: critical
        annotations:
          summary: "Shield thrust in safe state on {{ $labels.instance }}: {{ $labels.reason }}"
          description: >-
            The controller on {{ $labels.instance }} has been in its safe state
            for more than 15 s; the primary reason is "{{ $labels.reason }}".
            The advance has stopped. Find the cause in the HMI's alarm list and
            in `journalctl -u rt-controller`. Data faults (stale, out-of-range
            or non-finite measurements, gap storm, plant lost) clear by
            themselves after good samples return; law faults (barrier escape,
            non-finite law output, overrun budget) and an inconsistent
            measurement stay latched: fix the cause, then ACKNOWLEDGE and
            RESUME on the HMI.

      # Every active fault of the controller's fault set, one alert per fault
      # (the safe state above names only the primary one).
      - alert: ShieldFaultActive
        expr: shield_fault_active{reason!~"operator hold|service stopping"} == 1
        for: 30s
        labels:
          severity: warning
        annotations:
          summary: "Shield fault active on {{ $labels.instance }}: {{ $labels.reason }}"
          description: >-
            The fault "{{ $labels.reason }}" has been in the controller's active
            fault set on {{ $labels.instance }} for more than 30 s, so the
            controller stays in (or returns to) the safe state and a RESUME is
            refused until it clears. Sensor and link faults point at the plant
            side (sensor wiring, the plant adapter or emulator, its heartbeat);
            a barrier escape or overrun budget at the law or the host. See
            `journalctl -u rt-controller` for the values that tripped it.

      # The cycle's own deadline monitor: the controller trips (safe state,
      # "cycle overrun budget exceeded") at overrun_budget overruns within
      # overrun_window_periods (default 50 in 1000 periods). This warns far
      # below that: more than 1 overrun per 1000 cycles over 5 minutes.
      - alert: ShieldOverrunBudget
        expr: |
          increase(shield_cycle_overruns_total[5m])
            / increase(shield_cycles_total[5m])
          > 0.001
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Shield controller overruns above budget on {{ $labels.instance }}"
          description: >-
            {{ $value | humanizePercentage }} of the controller's cycles on
            {{ $labels.instance }} finished after the next deadline over the
            last 5 minutes (budget: 1 per 1000 cycles, 0.1 %). The controller
            itself trips at 50 in 1000. Check the host: another process on the
            RT CPU (isolcpus, CPUAffinity=), interrupts on it, frequency
            scaling or C-states, a missing SCHED_FIFO (shield_rt_privilege);
            see deploy/README.md "Host tuning".

      # The bridge is scraped, but telemetry has not arrived for 0.5 s
      # (shield_controller_connected is 0 exactly when the newest sample is
      # older than 0.5 s, or none arrived since the bridge started).
      - alert: ShieldControllerDisconnected
        expr: shield_controller_connected == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "No controller telemetry at the HMI bridge on {{ $labels.instance }}"
          description: >-
            hmi-bridge on {{ $labels.instance }} has received no telemetry from
            rt-controller for more than 30 s: the HMI shows NO DATA and every
            shield_* series of the controller is stale. Check
            `systemctl status rt-controller` (stopped, restarting, failed
            preflight) and that both run with the same SHIELD_IPC_PREFIX and
            SHIELD_IPC_ROOT_DIR. The controller may still be running the
            machine: do not assume the thrust is off.

      # Prometheus cannot scrape hmi-bridge at all (down, or the target is
      # missing from the configuration).
      - alert: ShieldBridgeDown
        expr: up{job="shield-hmi-bridge"} == 0 or absent(up{job="shield-hmi-bridge"})
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "HMI bridge{{ with $labels.instance }} {{ . }}{{ end }} not scraped"
          description: >-
            Prometheus has not scraped hmi-bridge's /metrics (job
            shield-hmi-bridge{{ if $labels.instance }}, {{ $labels.instance }}{{ end }})
            for more than 1 minute, or has no such target: nothing on the
            dashboard and no other shield alert is current. Check
            `systemctl status hmi-bridge`, the listen address ([hmi] listen,
            default 127.0.0.1:8080) and the network path from Prometheus.

      # The 99th percentile of the controller's wake-up latency over 5
      # minutes, from its own histogram of every cycle. 500 us is half the
      # 1 ms period; a stock kernel typically shows 90-220 us, a PREEMPT_RT
      # host with an isolated CPU far less (docs/PERFORMANCE.md §2).
      - alert: ShieldWakeLatencyP99
        expr: |
          histogram_quantile(0.99, rate(shield_cycle_wake_latency_seconds_bucket[5m]))
          > 0.0005
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Shield controller wake-up latency p99 {{ $value | humanizeDuration }} on {{ $labels.instance }}"
          description: >-
            The 99th percentile of the controller's wake-up latency on
            {{ $labels.instance }} has been above 500 us (half the 1 ms period)
            for more than 5 minutes. Late wake-ups lead to overruns and skipped
            cycles and, beyond the overrun budget, to a safe state. Check the
            host tuning (deploy/README.md "Host tuning": PREEMPT_RT kernel,
            isolated RT CPU, interrupts, C-states) and the RT privileges the
            controller obtained (shield_rt_privilege, the HMI's RT flags).

      # The barrier-Lyapunov margin: the controller trips at 1
      # ("barrier escape"). Sustained operation above 0.8 warns before that.
      - alert: ShieldBarrierMargin
        expr: shield_barrier_ratio > 0.8
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Shield barrier ratio {{ $value | printf \"%.2f\" }} on {{ $labels.instance }}"
          description: >-
            The barrier ratio |eta2|/kb2 on {{ $labels.instance }} has been above
            0.8 for more than 1 minute; at 1 the controller trips to the safe
            state (barrier escape). The ground load is changing faster than the
            law follows, or the setpoint is too high for it: lower the velocity
            setpoint and compare the load estimate with P_max on the dashboard.

      # A real-time measure the controller asked for was refused at start.
      - alert: ShieldRtPrivilegeMissing
        expr: shield_rt_privilege == 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Shield controller runs without {{ $labels.privilege }} on {{ $labels.instance }}"
          description: >-
            rt-controller on {{ $labels.instance }} started without the
            real-time measure "{{ $labels.privilege }}", so its timing is
            degraded. The start-up lines in `journalctl -u rt-controller` say
            why; check the unit's LimitRTPRIO=/LimitMEMLOCK=, CPUAffinity= and
            the udev rule for /dev/cpu_dma_latency (deploy/README.md).

      # The bridge ignores telemetry of a different schema version.
      - alert: ShieldSchemaRejected
        expr: increase(shield_hmi_telemetry_schema_rejected_total[5m]) > 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "HMI bridge on {{ $labels.instance }} rejects telemetry of another schema version"
          description: >-
            hmi-bridge on {{ $labels.instance }} ignored telemetry samples of a
            different schema version in the last 5 minutes: the bridge and the
            controller come from different releases. Install one release of the
            whole stack (the shield-plc package) and restart it.
