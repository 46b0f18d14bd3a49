description: "Paper Table 1 'VLT': 8 m, 14% obstruction, 41x41 DM, 41x41 non-modulated pyramid (images 1.5 D apart, 41 lambda/D field stop), 0 mag, 3 layers"
telescope: {diameter_m: 8.0, obstruction_ratio: 0.14, pupil_pixels: 164}
atmosphere: {r0_m: 0.16, L0_m: 30.0, heights_m: [0, 4000, 10000], cn2_fractions: [0.5, 0.35, 0.15],
             wind_speeds_mps: [10, 26, 35], wind_directions_deg: [0, 45, 180]}
dm: {actuators_across: 41, pitch_m: 0.2, coupling: 0.3, active_threshold: 0.02}
wfs: {kind: pyramid, subapertures: 41, modulation_lambda_over_d: 0.0, modulation_steps: 1,
      pupil_separation: 1.5, field_stop_lambda_over_d: 41,
      wavelength_m: 0.85e-6, magnitude: 0, photons_per_frame_0mag: 1.25e8}
# kl_fraction 0.7: with 85 % of the modes the non-modulated loop ran away after about 1300 frames (61 -> 1390 nm);
# with 70 % it held 64-67 nm per 1000 frames over 5000 at the searched gain 0.9
loop: {frame_rate_hz: 1000, delay_frames: 2, gain: 0.9, kl_fraction: 0.7, bootstrap: fit}
science: {wavelength_m: 1.65e-6, coronagraph: perfect}
eval: {gain_candidates: [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]}
# action_ratio 2: the non-modulated pyramid's capture range is small (benchmarks/capture_range.py); in 2625
# frames of a trained policy driving, its action RMS peaked at 1.65x the integrator level's.
# recapture_frames 100: a loop the fallback has lost is flattened and closed again with the modulated pyramid
# (benchmarks/trip_recovery.py --recapture-frames 0 100)
supervisor: {action_ratio: 2.0, recapture_frames: 100}
# warmup_noise 20: at 9 mag the default 40 nm of exploration lost the non-modulated loop in the first warm-up
# episode (115 -> 324 nm over 500 frames, growing); 20 nm held 84-103 nm (plain integrator: 73-85)
po4ao: {history_obs: 15, history_act: 15, episode_frames: 500, warmup_episodes: 10, warmup_noise: 20}
