description: "The VLT's physics in miniature: 2 m, 17x17 DM at 0.125 m, 16x16 pyramid (2 lambda/D modulation), VLT atmosphere, 2-frame delay (default)"
telescope: {diameter_m: 2.0, obstruction_ratio: 0.14, pupil_pixels: 64}
atmosphere: {r0_m: 0.16, L0_m: 30.0, heights_m: [0, 4000, 10000], cn2_fractions: [0.5, 0.35, 0.15],
             wind_speeds_mps: [10, 26, 35], wind_directions_deg: [0, 45, 180]}
dm: {actuators_across: 17, pitch_m: 0.125, coupling: 0.3, active_threshold: 0.1}
wfs: {kind: pyramid, subapertures: 16, modulation_lambda_over_d: 2.0, modulation_steps: 8,
      wavelength_m: 0.85e-6, magnitude: 0, photons_per_frame_0mag: 7.7e6}
loop: {frame_rate_hz: 1000, delay_frames: 2, gain: 0.5, kl_fraction: 0.85}
science: {wavelength_m: 1.65e-6, coronagraph: perfect}
po4ao: {history_obs: 15, history_act: 15, episode_frames: 500, warmup_episodes: 10}
