description: "Paper Table 1 'ELT': 40 m, 30% obstruction, 121x121 pyramid with 2 lambda/D modulation, ~10556 actuators"
telescope: {diameter_m: 40.0, obstruction_ratio: 0.30, pupil_pixels: 242}
atmosphere: {r0_m: 0.16, L0_m: 30.0, heights_m: [0, 4000, 10000], cn2_fractions: [0.5, 0.35, 0.15],
             wind_speeds_mps: [10, 26, 35], wind_directions_deg: [0, 45, 180]}
dm: {actuators_across: 121, pitch_m: 0.3333333333333333, coupling: 0.3, active_threshold: 0.14}
wfs: {kind: pyramid, subapertures: 121, modulation_lambda_over_d: 2.0, modulation_steps: 8,
      wavelength_m: 0.85e-6, magnitude: 0, photons_per_frame_0mag: 2.7e9}
loop: {frame_rate_hz: 1000, delay_frames: 2, gain: 0.4, kl_fraction: 0.85, bootstrap: fit}
science: {wavelength_m: 1.65e-6, coronagraph: perfect}
po4ao: {history_obs: 15, history_act: 15, episode_frames: 500, warmup_episodes: 10}
