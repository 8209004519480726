//! `--camera-noise`, shared by every command that renders the tote cameras.

#[derive(Debug, Clone, clap::Args)]
pub struct CameraArgs {
    /// Degrade the tote cameras' images as a real 3D camera would: a comma list of
    /// `height=MM` (Gaussian height noise), `dropout=P` (pixels with no return), `flip=Q`
    /// (pixels labelled object ↔ background), `shift=PX` (a camera offset drawn per
    /// episode), `edge=PX` (the object mask's boundary eroded or dilated, per episode), or
    /// `realistic` (height=5,dropout=0.03,flip=0.005,shift=1,edge=1). Drawn from each
    /// episode's seed; the goal image stays exact.
    #[arg(long = "camera-noise", value_name = "SPEC", default_value = "none")]
    pub camera_noise: crate::cell::CameraNoise,
}
