//! Build an ABTF from a [`FrameSource`]: back-rotate every frame about the
//! rotation centre, crop to the ROI, normalize by intensity and exposure and
//! write one plane per situation. Streaming and parallel over situations.
