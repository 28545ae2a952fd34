//! Following the learner's newest weights snapshot.

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use safepix_models::ls3::cem::PolicyModel;
use safepix_models::ls3::nets::{NetsConfig, policy_layout_hash};
use safepix_models::ls3::{Encoder, encoder_layout_hash};
use safepix_models::slac::SlacConfig;
use safepix_models::slac::acting::{SlacPolicy, policy_layout_hash as slac_layout_hash};
use safepix_models::{ModelDevice, load_module};
use safepix_shm_schemas::WeightsHeader;

/// What the snapshots of this run decode into.
#[derive(Debug, Clone)]
enum Expect {
    /// Collection runs: the LS³ encoder at initialisation.
    Encoder,
    /// LS³ runs: everything the planner needs, of this size.
    Ls3(NetsConfig),
    /// Safe SLAC runs: the latent model and actor, of this size.
    Slac(SlacConfig),
}

/// Keeps the newest valid snapshot loaded into the actor's model and the
/// version it acts with; refuses (and counts) snapshots that fail the header's
/// checksum, length or layout hash, or do not decode into the model.
pub struct WeightsFollower {
    run_id: u64,
    layout_hash: u64,
    device: ModelDevice,
    expect: Expect,
    encoder: Option<Encoder>,
    ls3: Option<PolicyModel>,
    /// The last [`SLAC_KEPT`] Safe SLAC policies loaded, oldest first, with
    /// their versions: an evaluation round acts with the one it names.
    slac: std::collections::VecDeque<(u64, SlacPolicy)>,
    version: u64,
    rejected: u64,
}

/// Safe SLAC policies a follower keeps (the newest and those before it).
pub const SLAC_KEPT: usize = 4;

impl std::fmt::Debug for WeightsFollower {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightsFollower")
            .field("version", &self.version)
            .field("rejected", &self.rejected)
            .finish()
    }
}

impl WeightsFollower {
    /// A follower of a collection run's encoder snapshots.
    pub fn new(run_id: u64) -> Self {
        let device = ModelDevice::flex();
        Self {
            run_id,
            layout_hash: encoder_layout_hash(&device),
            device,
            expect: Expect::Encoder,
            encoder: None,
            ls3: None,
            slac: std::collections::VecDeque::new(),
            version: 0,
            rejected: 0,
        }
    }

    /// A follower of an LS³ run's planner snapshots of size `nets`, loaded onto `device`.
    pub fn for_ls3(run_id: u64, nets: NetsConfig, device: ModelDevice) -> Self {
        Self {
            run_id,
            layout_hash: policy_layout_hash(&nets, &device),
            device,
            expect: Expect::Ls3(nets),
            encoder: None,
            ls3: None,
            slac: std::collections::VecDeque::new(),
            version: 0,
            rejected: 0,
        }
    }

    /// A follower of a Safe SLAC run's policy snapshots of size `cfg`, loaded onto `device`.
    pub fn for_slac(run_id: u64, cfg: SlacConfig, device: ModelDevice) -> Self {
        Self {
            run_id,
            layout_hash: slac_layout_hash(&cfg, &device),
            device,
            expect: Expect::Slac(cfg),
            encoder: None,
            ls3: None,
            slac: std::collections::VecDeque::new(),
            version: 0,
            rejected: 0,
        }
    }

    /// The newest Safe SLAC policy.
    pub fn slac(&self) -> Option<&SlacPolicy> {
        self.slac.back().map(|(_, p)| p)
    }

    /// The Safe SLAC policy of `version`, if it was loaded and is among the
    /// last [`SLAC_KEPT`].
    pub fn slac_version(&self, version: u64) -> Option<&SlacPolicy> {
        self.slac
            .iter()
            .find(|(v, _)| *v == version)
            .map(|(_, p)| p)
    }

    /// The policy version transitions are stamped with (0 = none yet).
    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    pub fn encoder(&self) -> Option<&Encoder> {
        self.encoder.as_ref()
    }

    /// The planner's networks of the newest LS³ snapshot.
    pub fn ls3(&self) -> Option<&PolicyModel> {
        self.ls3.as_ref()
    }

    /// Takes the newest snapshot, if a new one arrived; whether one was adopted.
    pub fn poll<S: Service>(&mut self, weights: &Subscriber<S, [u8], WeightsHeader>) -> bool {
        let mut newest = None;
        while let Ok(Some(sample)) = weights.receive() {
            newest = Some(sample);
        }
        let Some(sample) = newest else { return false };
        let before = self.version;
        if let Err(e) = self.accept(sample.user_header(), sample.payload()) {
            self.rejected += 1;
            crate::say(&format!("actor: refused weights snapshot: {e}"));
        }
        self.version != before
    }

    fn loaded(&self) -> bool {
        self.encoder.is_some() || self.ls3.is_some() || !self.slac.is_empty()
    }

    /// Validates and loads one snapshot (read in place from shared memory).
    pub fn accept(&mut self, header: &WeightsHeader, payload: &[u8]) -> Result<(), String> {
        if header.policy_version <= self.version && self.loaded() {
            return Ok(());
        }
        header
            .validate(self.run_id, self.layout_hash, payload)
            .map_err(|e| e.to_string())?;
        match &self.expect {
            Expect::Encoder => {
                let fresh = Encoder::init(&self.device);
                let loaded =
                    load_module(fresh, payload, &self.device).map_err(|e| e.to_string())?;
                self.encoder = Some(loaded);
            }
            Expect::Ls3(nets) => {
                let fresh = nets.policy(&self.device);
                let policy =
                    load_module(fresh, payload, &self.device).map_err(|e| e.to_string())?;
                self.ls3 = Some(PolicyModel {
                    policy,
                    device: self.device.clone(),
                    latent: nets.latent,
                });
            }
            Expect::Slac(cfg) => {
                let fresh = cfg.policy(&self.device);
                let policy =
                    load_module(fresh, payload, &self.device).map_err(|e| e.to_string())?;
                if self.slac.len() == SLAC_KEPT {
                    self.slac.pop_front();
                }
                self.slac.push_back((header.policy_version, policy));
            }
        }
        self.version = header.policy_version;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use safepix_models::save_module;
    use safepix_shm_schemas::{Algorithm, SCHEMA_VERSION, checksum};

    fn snapshot(run_id: u64, version: u64) -> (WeightsHeader, Vec<u8>) {
        let device = ModelDevice::flex();
        let bytes = save_module(&Encoder::init(&device));
        let header = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            algorithm: Algorithm::Collect as u32,
            run_id,
            layout_hash: encoder_layout_hash(&device),
            policy_version: version,
            byte_len: bytes.len() as u64,
            checksum: checksum(&bytes),
        };
        (header, bytes)
    }

    #[test]
    fn a_valid_snapshot_is_loaded_and_its_version_adopted() {
        let mut f = WeightsFollower::new(7);
        let (h, bytes) = snapshot(7, 3);
        f.accept(&h, &bytes).unwrap();
        assert_eq!(f.version(), 3);
        assert!(f.encoder().is_some());
    }

    #[test]
    fn corrupt_or_foreign_snapshots_are_refused_and_the_version_kept() {
        let mut f = WeightsFollower::new(7);
        let (h, bytes) = snapshot(7, 1);
        f.accept(&h, &bytes).unwrap();
        let (h2, mut bad) = snapshot(7, 2);
        bad[1000] ^= 0xff;
        assert!(f.accept(&h2, &bad).unwrap_err().contains("checksum"));
        let mut other_layout = h2;
        other_layout.layout_hash ^= 1;
        let (_, good2) = snapshot(7, 2);
        assert!(
            f.accept(&other_layout, &good2)
                .unwrap_err()
                .contains("layout")
        );
        assert!(
            f.accept(&h2, &good2[..good2.len() - 1]).is_err(),
            "truncated"
        );
        let (foreign, fb) = snapshot(8, 2);
        assert!(f.accept(&foreign, &fb).is_err(), "another run");
        assert_eq!(
            f.version(),
            1,
            "the actor keeps acting with the last good version"
        );
        // A well-formed header over bytes that are not a burn record.
        let junk = vec![0u8; 64];
        let mut h3 = h2;
        h3.byte_len = 64;
        h3.checksum = checksum(&junk);
        assert!(f.accept(&h3, &junk).is_err());
        assert_eq!(f.version(), 1);
    }

    #[test]
    fn an_ls3_follower_loads_planner_snapshots_and_refuses_encoders() {
        let device = ModelDevice::flex();
        let nets = safepix_models::ls3::preset::Preset::Smoke.nets(1, 2);
        let mut f = WeightsFollower::for_ls3(7, nets.clone(), device.clone());
        let bytes = save_module(&nets.policy(&device));
        let header = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            algorithm: Algorithm::Ls3 as u32,
            run_id: 7,
            layout_hash: policy_layout_hash(&nets, &device),
            policy_version: 4,
            byte_len: bytes.len() as u64,
            checksum: checksum(&bytes),
        };
        f.accept(&header, &bytes).unwrap();
        assert_eq!(f.version(), 4);
        assert!(f.ls3().is_some() && f.encoder().is_none());
        // An encoder snapshot has another layout: refused, version kept.
        let (enc_header, enc) = snapshot(7, 5);
        assert!(f.accept(&enc_header, &enc).unwrap_err().contains("layout"));
        assert_eq!(f.version(), 4);
    }

    #[test]
    fn a_slac_follower_loads_slac_snapshots_and_refuses_others() {
        use safepix_models::slac::SlacPreset;
        let device = ModelDevice::flex();
        let cfg = SlacPreset::Smoke.config(2);
        let mut f = WeightsFollower::for_slac(7, cfg.clone(), device.clone());
        let bytes = save_module(&cfg.policy(&device));
        let header = WeightsHeader {
            schema_version: SCHEMA_VERSION,
            algorithm: Algorithm::SafeSlac as u32,
            run_id: 7,
            layout_hash: slac_layout_hash(&cfg, &device),
            policy_version: 2,
            byte_len: bytes.len() as u64,
            checksum: checksum(&bytes),
        };
        f.accept(&header, &bytes).unwrap();
        assert_eq!(f.version(), 2);
        assert!(f.slac().is_some());
        // Another size's snapshot: refused for its layout, version kept.
        let big = SlacPreset::Cpu.config(2);
        let other = save_module(&big.policy(&device));
        let h2 = WeightsHeader {
            layout_hash: slac_layout_hash(&big, &device),
            policy_version: 3,
            byte_len: other.len() as u64,
            checksum: checksum(&other),
            ..header
        };
        assert!(f.accept(&h2, &other).unwrap_err().contains("layout"));
        let (enc_header, enc) = snapshot(7, 4);
        assert!(f.accept(&enc_header, &enc).is_err());
        assert_eq!(f.version(), 2);
    }

    #[test]
    fn a_slac_follower_keeps_its_last_policies_by_version() {
        use safepix_models::slac::SlacPreset;
        let device = ModelDevice::flex();
        let cfg = SlacPreset::Smoke.config(2);
        let mut f = WeightsFollower::for_slac(7, cfg.clone(), device.clone());
        let mut first = None;
        for version in 2..2 + SLAC_KEPT as u64 + 2 {
            // Each version its own initialisation, so they differ.
            let policy = cfg.policy(&device);
            let bytes = save_module(&policy);
            first.get_or_insert_with(|| bytes.clone());
            let header = WeightsHeader {
                schema_version: SCHEMA_VERSION,
                algorithm: Algorithm::SafeSlac as u32,
                run_id: 7,
                layout_hash: slac_layout_hash(&cfg, &device),
                policy_version: version,
                byte_len: bytes.len() as u64,
                checksum: checksum(&bytes),
            };
            f.accept(&header, &bytes).unwrap();
            let kept = f.slac_version(version).expect("the newest is kept");
            assert_eq!(save_module(kept), bytes, "version {version}");
            assert_eq!(save_module(f.slac().unwrap()), bytes);
        }
        let newest = 1 + SLAC_KEPT as u64 + 2;
        let oldest_kept = newest + 1 - SLAC_KEPT as u64;
        assert!(f.slac_version(oldest_kept).is_some());
        assert!(
            f.slac_version(oldest_kept - 1).is_none(),
            "only {SLAC_KEPT} kept"
        );
        assert!(f.slac_version(newest + 1).is_none());
        assert_ne!(
            save_module(f.slac_version(oldest_kept).unwrap()),
            first.unwrap()
        );
    }
}
