//! The paper's two baseline waypoint planners (section 5.1), swappable with the MI waypoint stage:
//! raster scanning and the clustering method. (Being written.)
#![warn(missing_docs)]
