"""Running a loop: the one frame path every driver steps (:mod:`.frames`), rollouts with their telemetry and
evaluations (:mod:`.rollout`), recording a run (:mod:`.recording`, :mod:`.telemetry`: the AOT files), the pure
metrics (:mod:`.metrics`), and the optional Gymnasium adapter on any loop (:mod:`.gym`)."""
