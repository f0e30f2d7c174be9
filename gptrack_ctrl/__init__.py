"""gptrack_ctrl: reference tracking with preview, classical LQ beside the GP self-tuning regulator."""
