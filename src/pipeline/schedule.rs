//! The order in which worker threads take groups (issue 25): the groups that train a
//! checkpoint first, then the others, each in experiment order ([`Queue::new`]),
//! except that a group whose checkpoint (its cache key,
//! [`super::Backend::checkpoint_key`]) another worker is training now waits, and the
//! worker takes the next group instead. When the training group finishes, the waiting
//! group runs and loads the checkpoint from the cache, so a checkpoint shared by
//! several groups is trained once whatever `--jobs` is. (Across processes the trainer's
//! lock on the cache entry does the same.) A worker waits only when every group left
//! shares a checkpoint that is being trained.
use std::collections::HashSet;
use std::sync::{Condvar, Mutex};

/// The groups not yet taken, and the checkpoints in training.
pub(super) struct Queue {
    /// Checkpoint key of each group (`None`: shares nothing).
    keys: Vec<Option<String>>,
    state: Mutex<State>,
    changed: Condvar,
}

struct State {
    /// Groups not yet taken, in experiment order.
    waiting: Vec<usize>,
    /// Keys of the groups running now.
    training: HashSet<String>,
    /// Keys of the groups that finished: their checkpoint is in the cache.
    trained: HashSet<String>,
    /// A group failed (or the run was interrupted): nobody takes another group.
    failed: bool,
}

impl Queue {
    /// The groups in the order they are taken: first every group that trains a
    /// checkpoint (the first group of each key), in experiment order, then the rest
    /// (groups that load a checkpoint trained before them, and groups without one).
    /// Training is the long part of a group; when the last trainings start earlier,
    /// the short groups fill the end of the run instead of one long training running
    /// alone at the end while the other workers are idle. Results do not depend on
    /// the order.
    pub(super) fn new(keys: Vec<Option<String>>) -> Self {
        let trains = |g: usize| {
            keys[g]
                .as_ref()
                .is_some_and(|k| keys.iter().position(|c| c.as_ref() == Some(k)) == Some(g))
        };
        let (mut waiting, rest): (Vec<usize>, Vec<usize>) =
            (0..keys.len()).partition(|&g| trains(g));
        waiting.extend(rest);
        Self {
            state: Mutex::new(State {
                waiting,
                training: HashSet::new(),
                trained: HashSet::new(),
                failed: false,
            }),
            keys,
            changed: Condvar::new(),
        }
    }

    /// The next group to run: the first waiting group whose checkpoint nobody is
    /// training; blocks while every waiting group's checkpoint is in training. `None`
    /// when no group is left or one failed. With it, whether an earlier group of this
    /// run already trained the group's checkpoint (then `--retrain` must not train it
    /// again: the group loads the entry that group saved).
    pub(super) fn take(&self) -> Option<(usize, bool)> {
        let mut st = self.state.lock().ok()?;
        loop {
            if st.failed || st.waiting.is_empty() {
                return None;
            }
            let free = st.waiting.iter().position(|&g| {
                self.keys[g]
                    .as_ref()
                    .is_none_or(|k| !st.training.contains(k))
            });
            if let Some(i) = free {
                let g = st.waiting.remove(i);
                let mut trained = false;
                if let Some(k) = &self.keys[g] {
                    trained = st.trained.contains(k);
                    st.training.insert(k.clone());
                }
                return Some((g, trained));
            }
            st = self.changed.wait(st).ok()?;
        }
    }

    /// Group `g` is finished (`ok`: without an error); its checkpoint is in the cache.
    pub(super) fn done(&self, g: usize, ok: bool) {
        if let Ok(mut st) = self.state.lock() {
            if let Some(k) = &self.keys[g] {
                st.training.remove(k);
                if ok {
                    st.trained.insert(k.clone());
                }
            }
            st.failed |= !ok;
        }
        self.changed.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(ks: &[Option<&str>]) -> Vec<Option<String>> {
        ks.iter().map(|k| k.map(str::to_string)).collect()
    }

    #[test]
    fn a_group_sharing_a_checkpoint_in_training_waits_and_others_pass_it() {
        let q = Queue::new(keys(&[Some("a"), Some("a"), None, Some("b")]));
        // The groups that train ("a" by 0, "b" by 3) come first.
        assert_eq!(q.take(), Some((0, false)));
        assert_eq!(q.take(), Some((3, false)));
        // Group 1 shares "a", which group 0 trains: the next worker takes group 2.
        assert_eq!(q.take(), Some((2, false)));
        q.done(0, true);
        assert_eq!(q.take(), Some((1, true)), "\"a\" is trained");
        q.done(1, true);
        q.done(2, true);
        q.done(3, true);
        assert_eq!(q.take(), None);
    }

    #[test]
    fn a_worker_blocks_until_the_shared_training_is_done() {
        let q = Queue::new(keys(&[Some("a"), Some("a")]));
        assert_eq!(q.take(), Some((0, false)));
        std::thread::scope(|s| {
            let second = s.spawn(|| q.take());
            std::thread::sleep(std::time::Duration::from_millis(50));
            assert!(!second.is_finished(), "group 1 must wait for group 0");
            q.done(0, true);
            assert_eq!(second.join().unwrap(), Some((1, true)));
        });
    }

    #[test]
    fn a_failure_stops_every_worker() {
        let q = Queue::new(keys(&[Some("a"), Some("a"), None]));
        assert_eq!(q.take(), Some((0, false)));
        std::thread::scope(|s| {
            let w = s.spawn(|| {
                let g = q.take();
                (g, q.take())
            });
            std::thread::sleep(std::time::Duration::from_millis(50));
            q.done(0, false);
            let (g, next) = w.join().unwrap();
            assert_eq!(g, Some((2, false)));
            assert_eq!(next, None, "no group after a failure");
        });
    }
}
