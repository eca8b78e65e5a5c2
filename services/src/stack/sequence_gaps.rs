//! The recorder's loss accounting for one topic: which samples each publisher lost.
//!
//! A publisher numbers its samples from 0 (`Header::seq`, stamped by the IPC layer), and a
//! restarted process is a new publisher: iceoryx2 gives every publisher port a new id, and the
//! process stamps its next `--instance` (`Header::instance`). So each sample is accounted to its
//! **stream**, the pair (publisher id, instance), never to the topic as a whole:
//!
//! * the first sample of a stream must be seq 0: a first seq `k > 0` means `k` samples lost
//!   (the new instance's first samples, or all but the tail of an instance met late);
//! * after that, a seq `k` above the next expected `n` means `k - n` lost;
//! * samples of an instance that arrive after a newer instance started go to their own stream;
//! * a second publisher on the topic (a test's injector, whose headers say instance 0 too) is
//!   a stream of its own: it fakes no gap in the producer's.
//!
//! A seq below the next expected cannot come from one iceoryx2 publisher (its samples reach a
//! subscriber in order); such a sample is counted but changes no loss. What the samples of a
//! killed instance were that never reached the recorder after its last one (the tail) no
//! sequence number can tell.

use uav_report::run_files::InstanceCounts;

/// Where a sample came from: the publisher port's id (iceoryx2's `UniquePublisherId`) and the
/// instance in its header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Origin {
    pub publisher: u128,
    pub instance: u64,
}

/// One stream's bookkeeping.
#[derive(Debug, Clone)]
struct Stream {
    origin: Origin,
    next_seq: u64,
    counts: InstanceCounts,
}

/// The streams of one topic, in the order of their first sample (a handful per run: one per
/// start of the producer, plus any foreign publisher; a linear search is the cheapest).
#[derive(Debug, Clone, Default)]
pub struct SequenceGaps {
    streams: Vec<Stream>,
}

impl SequenceGaps {
    /// Accounts the sample `seq` of `origin`; `written` says whether the recorder wrote it to
    /// its CSV (a malformed sample is counted, not written). Returns the samples found lost
    /// before it.
    pub fn record(&mut self, origin: Origin, seq: u64, written: bool) -> u64 {
        let i = match self.streams.iter().position(|s| s.origin == origin) {
            Some(i) => i,
            None => {
                self.streams.push(Stream {
                    origin,
                    // The first sample of a stream must be seq 0.
                    next_seq: 0,
                    counts: InstanceCounts {
                        publisher: self.streams.len() as u64,
                        instance: origin.instance,
                        first_seq: seq,
                        ..InstanceCounts::default()
                    },
                });
                self.streams.len() - 1
            }
        };
        let s = &mut self.streams[i];
        let lost = seq.saturating_sub(s.next_seq);
        s.counts.lost += lost;
        if seq >= s.next_seq {
            s.next_seq = seq + 1;
            s.counts.last_seq = seq;
        }
        if written {
            s.counts.rows += 1;
        } else {
            s.counts.malformed += 1;
        }
        lost
    }

    /// Each stream's counts, in the order of its first sample.
    pub fn counts(&self) -> Vec<InstanceCounts> {
        self.streams.iter().map(|s| s.counts).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PRODUCER_0: u128 = 0xA0;
    const PRODUCER_1: u128 = 0xA1;
    const FOREIGN: u128 = 0xF0;

    /// Feeds (publisher, instance, seq) in arrival order, every sample written; returns the
    /// total found lost and the streams.
    fn account(samples: &[(u128, u64, u64)]) -> (u64, Vec<InstanceCounts>) {
        let mut g = SequenceGaps::default();
        let lost = samples
            .iter()
            .map(|&(publisher, instance, seq)| {
                g.record(
                    Origin {
                        publisher,
                        instance,
                    },
                    seq,
                    true,
                )
            })
            .sum();
        (lost, g.counts())
    }

    fn stream(
        publisher: u64,
        instance: u64,
        seqs: (u64, u64),
        rows: u64,
        lost: u64,
    ) -> InstanceCounts {
        InstanceCounts {
            publisher,
            instance,
            first_seq: seqs.0,
            last_seq: seqs.1,
            rows,
            malformed: 0,
            lost,
        }
    }

    #[test]
    fn a_contiguous_sequence_loses_nothing_and_a_gap_is_counted() {
        let (lost, s) = account(&[(PRODUCER_0, 0, 0), (PRODUCER_0, 0, 1), (PRODUCER_0, 0, 2)]);
        assert_eq!((lost, s), (0, vec![stream(0, 0, (0, 2), 3, 0)]));
        let (lost, s) = account(&[(PRODUCER_0, 0, 0), (PRODUCER_0, 0, 1), (PRODUCER_0, 0, 5)]);
        assert_eq!((lost, s), (3, vec![stream(0, 0, (0, 5), 3, 3)]));
    }

    #[test]
    fn a_restarted_instance_starts_at_0_and_its_missing_first_samples_are_lost() {
        // Instance 0 dies after seq 2; instance 1's first two samples never arrive.
        let (lost, s) = account(&[
            (PRODUCER_0, 0, 0),
            (PRODUCER_0, 0, 1),
            (PRODUCER_0, 0, 2),
            (PRODUCER_1, 1, 2),
            (PRODUCER_1, 1, 3),
        ]);
        assert_eq!(lost, 2);
        assert_eq!(
            s,
            vec![stream(0, 0, (0, 2), 3, 0), stream(1, 1, (2, 3), 2, 2)]
        );
        // A clean restart: nothing lost, each instance on its own.
        let (lost, s) = account(&[(PRODUCER_0, 0, 0), (PRODUCER_1, 1, 0), (PRODUCER_1, 1, 1)]);
        assert_eq!(lost, 0);
        assert_eq!(
            s,
            vec![stream(0, 0, (0, 0), 1, 0), stream(1, 1, (0, 1), 2, 0)]
        );
    }

    #[test]
    fn a_late_sample_of_the_old_instance_is_its_own_and_fakes_no_gap() {
        let (lost, s) = account(&[
            (PRODUCER_0, 0, 0),
            (PRODUCER_1, 1, 0),
            (PRODUCER_0, 0, 1), // queued before the new instance's first, read after it
            (PRODUCER_1, 1, 1),
            (PRODUCER_0, 0, 3), // and one lost in between
        ]);
        assert_eq!(lost, 1);
        assert_eq!(
            s,
            vec![stream(0, 0, (0, 3), 3, 1), stream(1, 1, (0, 1), 2, 0)]
        );
    }

    #[test]
    fn a_foreign_publisher_interleaved_with_the_same_instance_fakes_no_gap() {
        // The injector's headers say instance 0 as the producer's do; its own seqs from 0.
        let mut samples = Vec::new();
        for seq in 0..100 {
            samples.push((PRODUCER_0, 0, seq));
            if seq % 3 == 0 {
                samples.push((FOREIGN, 0, seq / 3));
            }
        }
        let (lost, s) = account(&samples);
        assert_eq!(lost, 0);
        assert_eq!(
            s,
            vec![stream(0, 0, (0, 99), 100, 0), stream(1, 0, (0, 33), 34, 0)]
        );
    }

    #[test]
    fn a_malformed_sample_is_counted_in_its_stream_but_not_as_a_row() {
        let mut g = SequenceGaps::default();
        let o = Origin {
            publisher: FOREIGN,
            instance: 0,
        };
        assert_eq!(g.record(o, 0, false), 0);
        assert_eq!(g.record(o, 2, false), 1);
        let c = g.counts();
        assert_eq!((c[0].rows, c[0].malformed, c[0].lost), (0, 2, 1));
    }

    #[test]
    fn a_sequence_number_going_back_in_one_stream_counts_no_loss() {
        let (lost, s) = account(&[(PRODUCER_0, 0, 0), (PRODUCER_0, 0, 4), (PRODUCER_0, 0, 2)]);
        assert_eq!(lost, 3);
        assert_eq!(s, vec![stream(0, 0, (0, 4), 3, 3)]);
    }
}
