description: "Test bench: 1 m, 9x9 DM at 0.125 m, 8x8 pyramid (2 lambda/D modulation), fast winds, short episodes"
telescope: {diameter_m: 1.0, obstruction_ratio: 0.0, pupil_pixels: 32}
atmosphere: {r0_m: 0.16, L0_m: 30.0, heights_m: [0, 4000], cn2_fractions: [0.6, 0.4],
             wind_speeds_mps: [20, 30], wind_directions_deg: [0, 90]}
dm: {actuators_across: 9, pitch_m: 0.125, coupling: 0.3, active_threshold: 0.1}
wfs: {kind: pyramid, subapertures: 8, modulation_lambda_over_d: 2.0, modulation_steps: 8,
      wavelength_m: 0.85e-6, magnitude: 0, photons_per_frame_0mag: 1.9e+6}
loop: {frame_rate_hz: 1000, delay_frames: 2, gain: 0.5, kl_fraction: 0.85}
science: {wavelength_m: 1.65e-6, coronagraph: perfect, strehl_every: 5}
po4ao: {history_obs: 4, history_act: 4, ensemble_size: 3, filters: 16, episode_frames: 200,
        warmup_episodes: 5, warmup_noise: 40, dynamics_iterations: 20, policy_iterations: 10}
eval: {frames: 200, settle_frames: 50, gain_candidates: [0.2, 0.4, 0.6, 0.8, 1.0, 1.2], gain_search_frames: 150}
eof: {bootstrap_frames: 50}
# one torch thread: tiny's networks gain nothing from more, and the test suite runs two workers on two cores
threads: {training: 1}
