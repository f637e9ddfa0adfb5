"""The autopilot: reference trajectories, virtual control, NFTSMC and SMC
controllers, control allocation. Pure math; it never imports plant_emulator."""
