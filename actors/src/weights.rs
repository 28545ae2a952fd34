//! Following the learner's newest weights snapshot.

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use safepix_models::ls3::{Encoder, encoder_layout_hash};
use safepix_models::{ModelDevice, load_module};
use safepix_shm_schemas::WeightsHeader;

/// Keeps the newest valid snapshot loaded into the actor's model and the
/// version it acts with; refuses (and counts) snapshots that fail the header's
/// checksum, length or layout hash, or do not decode into the model.
pub struct WeightsFollower {
    run_id: u64,
    layout_hash: u64,
    device: ModelDevice,
    encoder: Option<Encoder>,
    version: u64,
    rejected: u64,
}

impl std::fmt::Debug for WeightsFollower {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightsFollower")
            .field("version", &self.version)
            .field("rejected", &self.rejected)
            .finish()
    }
}

impl WeightsFollower {
    pub fn new(run_id: u64) -> Self {
        let device = ModelDevice::flex();
        Self {
            run_id,
            layout_hash: encoder_layout_hash(&device),
            device,
            encoder: None,
            version: 0,
            rejected: 0,
        }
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

    /// Takes the newest snapshot, if a new one arrived.
    pub fn poll<S: Service>(&mut self, weights: &Subscriber<S, [u8], WeightsHeader>) {
        let mut newest = None;
        while let Ok(Some(sample)) = weights.receive() {
            newest = Some(sample);
        }
        let Some(sample) = newest else { return };
        if let Err(e) = self.accept(sample.user_header(), sample.payload()) {
            self.rejected += 1;
            eprintln!("actor: refused weights snapshot: {e}");
        }
    }

    /// Validates and loads one snapshot (read in place from shared memory).
    pub fn accept(&mut self, header: &WeightsHeader, payload: &[u8]) -> Result<(), String> {
        if header.policy_version <= self.version && self.encoder.is_some() {
            return Ok(());
        }
        header
            .validate(self.run_id, self.layout_hash, payload)
            .map_err(|e| e.to_string())?;
        let fresh = Encoder::init(&self.device);
        let loaded = load_module(fresh, payload, &self.device).map_err(|e| e.to_string())?;
        self.encoder = Some(loaded);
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
}
