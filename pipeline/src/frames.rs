//! The frame types streams carry, as one enum ([`FrameType`], keyed by
//! schema name) and one bound ([`Frame`]) for code generic over them.

use std::fmt::Debug;

use iceoryx2::prelude::ZeroCopySend;
use magpipe_schemas::{
    BaseRow, CorrectedFrame, FrameType, GeoFrame, GeoLineFrame, GeoTargetFrame, NavFrame, PoseRow, PrecalRow,
    PrecalibratedFrame, RawFrame, Record, StopRow, TargetFrame, TruthFrame,
};

use crate::transport::HasSeq;

/// A frame type a stream can carry: fixed-size, shared-memory safe, with a
/// column contract and a `seq`.
pub trait Frame: Record + HasSeq + ZeroCopySend + Debug + Copy + Send + Sync + 'static {}

impl<T: Record + HasSeq + ZeroCopySend + Debug + Copy + Send + Sync + 'static> Frame for T {}

/// Code generic over the frame type, run for a type known at run time.
pub trait FrameVisitor {
    type Output;
    fn visit<T: Frame>(self) -> Self::Output;
}

/// Runs `v` for the Rust type of frame type `t`: the one place that maps
/// a schema name to a type.
pub fn with_frame_type<V: FrameVisitor>(t: FrameType, v: V) -> V::Output {
    match t {
        FrameType::Raw => v.visit::<RawFrame>(),
        FrameType::Corrected => v.visit::<CorrectedFrame>(),
        FrameType::Target => v.visit::<TargetFrame>(),
        FrameType::Truth => v.visit::<TruthFrame>(),
        FrameType::Precalibrated => v.visit::<PrecalibratedFrame>(),
        FrameType::PrecalSolution => v.visit::<PrecalRow>(),
        FrameType::BenchStop => v.visit::<StopRow>(),
        FrameType::BaseSolution => v.visit::<BaseRow>(),
        FrameType::PoseSolution => v.visit::<PoseRow>(),
        FrameType::Nav => v.visit::<NavFrame>(),
        FrameType::Geo => v.visit::<GeoFrame>(),
        FrameType::GeoTarget => v.visit::<GeoTargetFrame>(),
        FrameType::GeoLine => v.visit::<GeoLineFrame>(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Name;
    impl FrameVisitor for Name {
        type Output = &'static str;
        fn visit<T: Frame>(self) -> &'static str {
            T::SCHEMA_NAME
        }
    }

    #[test]
    fn every_frame_type_maps_to_the_type_of_its_schema_name() {
        for t in FrameType::ALL {
            assert_eq!(with_frame_type(t, Name), t.schema_name());
            assert_eq!(FrameType::from_schema_name(t.schema_name()), Some(t));
        }
        assert_eq!(FrameType::from_schema_name("frame"), None);
    }
}
