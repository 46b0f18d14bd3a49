# PO4AO on pyRTC 2.1 (soft-RTC, all components as threads of one process) with pyRTC's HCIPy simulated
# hardware: a 2 m telescope, an 8x8 Shack-Hartmann (12 pixels a lenslet), a 9x9 mirror (61 actuators in the
# pupil), 40 KL modes, r0 0.4 m (0.6 m at the sensor's 700 nm: 2.4 sub-apertures).
# Run it with docs/tutorials/pyrtc.md; tests/test_pyrtc.py runs it headless, with smaller training settings.

manager:
  mode: soft-rtc

hcipy:                      # the shared simulation: pupil, mirror, sensor, frozen-flow atmosphere
  class_name: pyrtc.hardware.hcipy_interface.HCIPyInterface
  use_atmosphere: false     # off for the calibration; add_atmosphere() before closing the loop
  param:
    telescope_diameter: 2.0
    num_lenslets: 8
    pixels_per_lenslet: 12
    num_actuators_across: 9
    r0: 0.4                 # m at 500 nm
    L0: 25.0
    wind_speed: 20.0        # m/s, at frame_rate: 2 cm (0.08 actuator pitch) a frame
    frame_rate: 1000.0      # the atmosphere's time step per exposure
    science_num_airy: 8
    seed: 1

wfs:
  class_name: po4ao.rtc.pyrtc.PacedHCIPyWFSensor
  resource: hcipy
  name: hcipy_shwfs
  width: 96
  height: 96
  rate_hz: 80               # exposures a second of wall time (a camera's rate; 0: as fast as the CPU)
  functions: [expose]

wfc:
  class_name: pyrtc.hardware.hcipy_interface.HCIPyWFCorrector
  resource: hcipy
  name: hcipy_dm
  num_actuators: 61         # HCIPy's count of actuators in the pupil (it overrides this)
  num_modes: 40
  basis: {type: kl, r0: 0.4, L0: 25.0}   # peak-normalised KL modes, metres of surface per coefficient
  functions: [send_to_hardware]

slopes:
  type: SHWFS
  signal_type: slopes
  sub_ap_spacing: 12
  sub_ap_offset_x: 0
  sub_ap_offset_y: 0
  ref_slope_count: 20
  functions: [compute_signal]

loop:                       # pyRTC's own loop (required): its integrator, stopped while PO4AO runs
  gain: 0.3
  functions: []

po4ao:                      # the PO4AO loop: a pyRTC Loop, calibrated as one (compute_im, im_file)
  class_name: po4ao.rtc.pyrtc.PO4AOLoop
  resource: wfc             # hands it the corrector: its M2C, 2-D layout and command_cap
  gain: 0.3                 # the integrator's: PO4AO's warm-up, policy base and supervisor fallback
  poke_amp: 2.0e-8          # m of surface per KL coefficient (peak)
  num_iters_im: 3
  im_settle_frames: 2
  watchdog_timeout: 1.0
  functions: [po4ao_control]
  po4ao:
    unit: nm                # po4ao's command unit: nm of mirror surface
    command_scale: 1.0e9    # nm per pyRTC actuator unit (HCIPy: metres)
    frame_rate_hz: 80
    hcipy_metric: true      # the mirror's pupil inner product (HCIPy influence functions)
    delay_frames: 2
    config:
      warmup_noise: 5.0  # in `unit`: a few % of the open-loop residual
      episode_frames: 300
      warmup_episodes: 3
      history_obs: 4
      history_act: 4
      ensemble_size: 3
      filters: 16
      handover_dynamics_iterations: 100
      handover_policy_iterations: 50
    runtime:
      concurrent: true      # train in a learner process beside the loop: the frames never wait
      device: cpu
    supervisor:
      reference_frames: 150
