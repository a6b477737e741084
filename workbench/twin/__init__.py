"""The digital twin of a feed drive: the physics-based model Ĥ = Ĝ·C (LPFBS pre-compensation) and
the data-driven correction (hybrid model, RLS, internal model of the cutting-force harmonics)."""
