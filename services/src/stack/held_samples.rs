//! The recorder's samples as data, before any of them is text: the accepted samples of one
//! drain ([`Batch`]) and, in lockstep, every sample of the flight held in memory until the
//! files are written ([`HeldSamples`]). Both keep the `#[repr(C)]` messages themselves, copied
//! out of shared memory, per topic in arrival order.
//!
//! Held samples live in chunks of [`CHUNK_BYTES`] that never move once allocated (no vector
//! doubles and copies hundreds of MB mid-flight), so the memory they take is what
//! [`HeldSamples::bytes`] counts: the samples and at most one partly filled chunk per topic.

use uav_msgs::{Actuator, AttitudeSetpoint, Camera, Event, Imu, Truth};

/// The size of one chunk of held samples.
pub const CHUNK_BYTES: usize = 64 * 1024;

/// The accepted samples of one drain (or of a few, appended), per topic in arrival order.
#[derive(Debug, Clone, Default)]
pub struct Batch {
    pub truth: Vec<Truth>,
    pub setpoint: Vec<AttitudeSetpoint>,
    pub actuator: Vec<Actuator>,
    pub events: Vec<Event>,
    pub imu: Vec<Imu>,
    pub camera: Vec<Camera>,
}

impl Batch {
    /// Samples of every topic.
    pub fn len(&self) -> usize {
        self.truth.len()
            + self.setpoint.len()
            + self.actuator.len()
            + self.events.len()
            + self.imu.len()
            + self.camera.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Empties it, keeping the allocations for the next drain.
    pub fn clear(&mut self) {
        self.truth.clear();
        self.setpoint.clear();
        self.actuator.clear();
        self.events.clear();
        self.imu.clear();
        self.camera.clear();
    }

    /// Appends a later batch, topic by topic.
    pub fn append(&mut self, later: &mut Batch) {
        self.truth.append(&mut later.truth);
        self.setpoint.append(&mut later.setpoint);
        self.actuator.append(&mut later.actuator);
        self.events.append(&mut later.events);
        self.imu.append(&mut later.imu);
        self.camera.append(&mut later.camera);
    }
}

/// One topic's held samples, in arrival order, in chunks of [`CHUNK_BYTES`].
#[derive(Debug, Clone)]
pub struct Held<T> {
    chunks: Vec<Vec<T>>,
    len: usize,
}

impl<T> Default for Held<T> {
    fn default() -> Self {
        Self {
            chunks: Vec::new(),
            len: 0,
        }
    }
}

impl<T: Copy> Held<T> {
    /// Samples per chunk.
    const PER_CHUNK: usize = if size_of::<T>() >= CHUNK_BYTES {
        1
    } else {
        CHUNK_BYTES / size_of::<T>()
    };

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bytes its chunks take once it holds `len` samples.
    fn bytes_at(len: usize) -> usize {
        len.div_ceil(Self::PER_CHUNK) * Self::PER_CHUNK * size_of::<T>()
    }

    /// Bytes its chunks take.
    pub fn bytes(&self) -> usize {
        Self::bytes_at(self.len)
    }

    /// Appends samples, filling the last chunk before it allocates the next.
    pub fn extend(&mut self, mut more: &[T]) {
        while !more.is_empty() {
            if self
                .chunks
                .last()
                .is_none_or(|c| c.len() == Self::PER_CHUNK)
            {
                self.chunks.push(Vec::with_capacity(Self::PER_CHUNK));
            }
            let last = self.chunks.last_mut().expect("a chunk with room");
            let n = (Self::PER_CHUNK - last.len()).min(more.len());
            last.extend_from_slice(&more[..n]);
            self.len += n;
            more = &more[n..];
        }
    }

    /// The `i`-th sample held.
    pub fn get(&self, i: usize) -> Option<&T> {
        self.chunks
            .get(i / Self::PER_CHUNK)
            .and_then(|c| c.get(i % Self::PER_CHUNK))
    }

    /// Every sample, in arrival order.
    pub fn iter(&self) -> impl Iterator<Item = &T> {
        self.chunks.iter().flatten()
    }
}

/// The samples a lockstep recorder holds, per topic in arrival order.
#[derive(Debug, Clone, Default)]
pub struct HeldSamples {
    pub truth: Held<Truth>,
    pub setpoint: Held<AttitudeSetpoint>,
    pub actuator: Held<Actuator>,
    pub events: Held<Event>,
    pub imu: Held<Imu>,
    pub camera: Held<Camera>,
}

impl HeldSamples {
    /// Bytes held (whole chunks).
    pub fn bytes(&self) -> usize {
        self.truth.bytes()
            + self.setpoint.bytes()
            + self.actuator.bytes()
            + self.events.bytes()
            + self.imu.bytes()
            + self.camera.bytes()
    }

    /// Bytes held once `batch` is appended.
    pub fn bytes_with(&self, batch: &Batch) -> usize {
        Held::<Truth>::bytes_at(self.truth.len() + batch.truth.len())
            + Held::<AttitudeSetpoint>::bytes_at(self.setpoint.len() + batch.setpoint.len())
            + Held::<Actuator>::bytes_at(self.actuator.len() + batch.actuator.len())
            + Held::<Event>::bytes_at(self.events.len() + batch.events.len())
            + Held::<Imu>::bytes_at(self.imu.len() + batch.imu.len())
            + Held::<Camera>::bytes_at(self.camera.len() + batch.camera.len())
    }

    pub fn append(&mut self, batch: &Batch) {
        self.truth.extend(&batch.truth);
        self.setpoint.extend(&batch.setpoint);
        self.actuator.extend(&batch.actuator);
        self.events.extend(&batch.events);
        self.imu.extend(&batch.imu);
        self.camera.extend(&batch.camera);
    }

    /// Samples of every topic.
    pub fn len(&self) -> usize {
        self.truth.len()
            + self.setpoint.len()
            + self.actuator.len()
            + self.events.len()
            + self.imu.len()
            + self.camera.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use uav_msgs::Header;

    fn imu(seq: u64) -> Imu {
        Imu {
            header: Header {
                seq,
                ..Header::default()
            },
            ..Imu::default()
        }
    }

    #[test]
    fn held_samples_come_back_in_arrival_order_across_chunks() {
        let per_chunk = Held::<Imu>::PER_CHUNK;
        let mut held = Held::<Imu>::default();
        let all: Vec<Imu> = (0..(2 * per_chunk + 7) as u64).map(imu).collect();
        // in uneven pieces, one of them across a chunk boundary
        for piece in [&all[..3], &all[3..per_chunk + 5], &all[per_chunk + 5..]] {
            held.extend(piece);
        }
        assert_eq!(held.len(), all.len());
        let seqs: Vec<u64> = held.iter().map(|m| m.header.seq).collect();
        assert_eq!(seqs, (0..all.len() as u64).collect::<Vec<_>>());
        assert_eq!(held.get(per_chunk).unwrap().header.seq, per_chunk as u64);
        assert!(held.get(all.len()).is_none());
        assert_eq!(held.chunks.len(), 3);
        assert!(held.chunks.iter().all(|c| c.capacity() == per_chunk));
    }

    #[test]
    fn the_bytes_counted_are_whole_chunks_and_known_before_appending() {
        let mut held = HeldSamples::default();
        assert_eq!(held.bytes(), 0);
        let mut batch = Batch::default();
        batch.imu.push(imu(0));
        batch.truth.push(Truth::default());
        let expected = held.bytes_with(&batch);
        held.append(&batch);
        assert_eq!(held.bytes(), expected);
        // one chunk per topic that has a sample, whatever their sizes
        let per = |size: usize| CHUNK_BYTES / size * size;
        assert_eq!(
            held.bytes(),
            per(size_of::<Imu>()) + per(size_of::<Truth>())
        );
        assert!(held.bytes() <= 2 * CHUNK_BYTES);
        assert_eq!(held.len(), 2);
    }
}
