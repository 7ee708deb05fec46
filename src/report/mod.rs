//! HTML and CSV defect reports: issue 5. Being written.
