description: "MagAO-X-like bench: 6.5 m, ALPAO-97 woofer (11x11), 24x24 pyramid with 3 lambda/D modulation, one 30 m/s layer played on the woofer, Lyot coronagraph"
telescope: {diameter_m: 6.5, obstruction_ratio: 0.0, pupil_pixels: 96}
# injection dm: as in the paper's MagAO-X experiment, the phase screen is run across the woofer itself (its
# least-squares fit), so there is no fitting error; `--set atmosphere.injection=pupil` puts it in the pupil
atmosphere: {r0_m: 0.16, L0_m: 30.0, heights_m: [0], cn2_fractions: [1.0], wind_speeds_mps: [30], wind_directions_deg: [0],
             injection: dm}
dm: {actuators_across: 11, pitch_m: 0.65, coupling: 0.3, active_threshold: 0.1}
wfs: {kind: pyramid, subapertures: 24, modulation_lambda_over_d: 3.0, modulation_steps: 12,
      wavelength_m: 0.85e-6, magnitude: 0, photons_per_frame_0mag: 8.1e7}
loop: {frame_rate_hz: 1000, delay_frames: 2, gain: 0.5, kl_fraction: 1.0}
science: {wavelength_m: 1.65e-6, coronagraph: lyot, lyot_mask_radius_lambda_over_d: 2.5}
po4ao: {history_obs: 10, history_act: 10, episode_frames: 500, warmup_episodes: 10}
