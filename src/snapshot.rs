//! `safepix snapshot`: a frame of an environment as a PNG, so a user sees what
//! the agent sees.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use safepix_envs::{Env, EnvKind, FRAME_BYTES, FRAME_SIDE, PolicyKind, make_env, make_policy};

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
    /// Safety-Gym tasks: the top-down debug camera instead of the robot's.
    #[arg(long)]
    pub top_down: bool,
}

/// Steps `env` with the scripted `args.policy` for `args.steps` steps from `reset(args.seed)`.
fn drive(env: &mut dyn Env, args: &SnapshotArgs) -> anyhow::Result<()> {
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
    Ok(())
}

pub fn run(args: &SnapshotArgs) -> anyhow::Result<i32> {
    use safepix_envs::safety_gym::{ACTION_REPEAT, ActionRepeat, SafetyGym, SafetyGymConfig};
    let mut frame = vec![0u8; FRAME_BYTES];
    let state = match args.env.safety_gym() {
        Some(task) => {
            // Built concretely for its top-down camera.
            let mut env =
                ActionRepeat::new(SafetyGym::new(SafetyGymConfig::new(task)), ACTION_REPEAT);
            drive(&mut env, args)?;
            if args.top_down {
                env.inner().render_top_down(&mut frame)?;
            } else {
                env.render_into(&mut frame)?;
            }
            env.state().to_vec()
        }
        None => {
            anyhow::ensure!(
                !args.top_down,
                "--top-down is the Safety-Gym tasks' debug camera"
            );
            let mut env = make_env(args.env, args.policy);
            drive(env.as_mut(), args)?;
            env.render_into(&mut frame)?;
            env.state().to_vec()
        }
    };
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
        state
    );
    Ok(0)
}
