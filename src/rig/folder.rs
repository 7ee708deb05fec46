//! Capture folders (DESIGN.md contract): `capture.csv` (rig or dome form),
//! an RTI `.lp` file, optional `capture.toml`.
