# One of each fault, spread over a day (the chaos day: `evdispatch hil --config
# config/ell-sim.yaml --date 2016-06-16 --cases bess_evcs --faults config/faults-day.yaml`).
# `at` is local time on the run's day; what each fault does: docs/faults.md.
faults:
  - {kind: pmu_silent, target: PMU-B02, at: "07:30", duration_s: 300}
  - {kind: bad_frames, target: PMU-B03, at: "08:30", count: 20}
  - {kind: link_down, target: EVCS1, at: "10:00", duration_s: 120}
  - {kind: device_reboot, target: BESS1, at: "12:00", duration_s: 90}
  - {kind: pmu_gross_error, target: PMU-B04, at: "13:00", duration_s: 300, channel: v, error_pct: 3}
  - {kind: link_down, target: BESS2, at: "14:00", duration_s: 60}
  - {kind: device_reboot, target: EVCS2, at: "15:00", duration_s: 120}
  - {kind: controller_kill, at: "16:00", duration_s: 90}
  - {kind: clock_step, at: "16:30", step_s: -20}
  - {kind: planner_crash, at: "22:00"}
