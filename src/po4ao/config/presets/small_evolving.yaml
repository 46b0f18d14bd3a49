description: "small whose seeing and winds wander during a run: r0, and each layer's wind speed and direction, random walks of 2 s correlation time (r0 spread 25 %, speeds 30 %, directions 20 degrees), frozen flow in between; the minutes of a night compressed into the seconds of a run"
telescope: {diameter_m: 2.0, obstruction_ratio: 0.14, pupil_pixels: 64}
atmosphere: {r0_m: 0.16, L0_m: 30.0, heights_m: [0, 4000, 10000], cn2_fractions: [0.5, 0.35, 0.15],
             wind_speeds_mps: [10, 26, 35], wind_directions_deg: [0, 45, 180]}
dm: {actuators_across: 17, pitch_m: 0.125, coupling: 0.3, active_threshold: 0.1}
wfs: {kind: pyramid, subapertures: 16, modulation_lambda_over_d: 2.0, modulation_steps: 8,
      wavelength_m: 0.85e-6, magnitude: 0, photons_per_frame_0mag: 7.7e6}
loop: {frame_rate_hz: 1000, delay_frames: 2, gain: 0.5, kl_fraction: 0.85}
science: {wavelength_m: 1.65e-6, coronagraph: perfect}
po4ao: {history_obs: 15, history_act: 15, episode_frames: 500, warmup_episodes: 10}
# On sky the seeing and the winds change over minutes; a run here lasts seconds (a training of 40 episodes, 20 s), so
# the walks' correlation time is 2 s: every few episodes the controller meets conditions its data set did not hold.
evolution: {time_scale_s: 2.0, r0_log_spread: 0.25, wind_speed_log_spread: 0.3, wind_direction_spread_deg: 20}
