//! Accuracy benchmark of the inspection on the virtual rig: issue 3 item 10. Being written.
