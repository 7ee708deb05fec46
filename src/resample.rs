//! Back-rotation resampling (nearest, bilinear, Catmull-Rom bicubic).
