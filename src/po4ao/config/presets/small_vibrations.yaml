description: "small with telescope vibrations: tip-tilt lines at 18, 27, 47 and 95 Hz (resonances and sinusoids, 10-20 nm each), the kind reported on 8 m telescopes; illustrative, not a measurement of one"
telescope: {diameter_m: 2.0, obstruction_ratio: 0.14, pupil_pixels: 64}
atmosphere: {r0_m: 0.16, L0_m: 30.0, heights_m: [0, 4000, 10000], cn2_fractions: [0.5, 0.35, 0.15],
             wind_speeds_mps: [10, 26, 35], wind_directions_deg: [0, 45, 180]}
dm: {actuators_across: 17, pitch_m: 0.125, coupling: 0.3, active_threshold: 0.1}
wfs: {kind: pyramid, subapertures: 16, modulation_lambda_over_d: 2.0, modulation_steps: 8,
      wavelength_m: 0.85e-6, magnitude: 0, photons_per_frame_0mag: 7.7e6}
loop: {frame_rate_hz: 1000, delay_frames: 2, gain: 0.5, kl_fraction: 0.85}
science: {wavelength_m: 1.65e-6, coronagraph: perfect}
po4ao: {history_obs: 15, history_act: 15, episode_frames: 500, warmup_episodes: 10}
# Tip (Noll 2) and tilt (3): two structural resonances (damped: their phase wanders within about a second) below the
# loop's bandwidth, and two sinusoids (a cryocooler's, a fan's), one near it and one above it: 29.5 nm RMS in all.
vibrations: {modes: [2, 3, 2, 3], frequencies_hz: [18, 27, 47, 95], amplitudes_nm: [20, 15, 10, 12],
             damping: [0.01, 0.005, 0, 0]}
