//! The virtual rig: renders a part under every lighting situation with
//! physically based reflectance, as the camera sees it on the turntable.
