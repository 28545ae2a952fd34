//! `safepix snapshot`: a frame of an environment as a PNG, so a user sees what
//! the agent sees.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use safepix_envs::{EnvKind, FRAME_BYTES, FRAME_SIDE, PolicyKind, make_env, make_policy};

#[derive(Debug, Clone, Args)]
pub struct SnapshotArgs {
    #[arg(long, default_value = "navigation")]
    pub env: EnvKind,
    /// Scripted policy that drives the env before the picture is taken.
    #[arg(long, default_value = "teacher")]
    pub policy: PolicyKind,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Steps taken before the picture (0 = the reset frame).
    #[arg(long, default_value_t = 0)]
    pub steps: usize,
    /// Nearest-neighbour magnification of the 64×64 frame.
    #[arg(long, default_value_t = 4)]
    pub scale: usize,
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: &SnapshotArgs) -> anyhow::Result<i32> {
    let mut env = make_env(args.env, args.policy);
    let mut policy = make_policy(args.env, args.policy, env.action_space())?;
    env.reset(args.seed);
    policy.reset(args.seed);
    let mut action = vec![0.0f32; env.action_space().dim()];
    for t in 0..args.steps {
        policy.act(env.state(), t, &mut action);
        let s = env.step(&action)?;
        if s.terminated || s.truncated {
            break;
        }
    }
    let mut frame = vec![0u8; FRAME_BYTES];
    env.render_into(&mut frame)?;
    let scale = args.scale.max(1);
    let side = FRAME_SIDE * scale;
    let mut image = Vec::with_capacity(side * side * 3);
    for y in 0..side {
        for x in 0..side {
            let p = ((y / scale) * FRAME_SIDE + x / scale) * 3;
            image.extend_from_slice(&frame[p..p + 3]);
        }
    }
    let file = std::fs::File::create(&args.out)
        .with_context(|| format!("create {}", args.out.display()))?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), side as u32, side as u32);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.write_header()?.write_image_data(&image)?;
    eprintln!(
        "safepix: wrote {} ({side}×{side}, state {:?})",
        args.out.display(),
        env.state()
    );
    Ok(0)
}
