//! Subtask progression at serving time (beside [`crate::discovery`], which finds the
//! subtasks): a frame gets the reward of its episode's current subtask; when that
//! subtask's classifier has fired `hold_frames` consecutive frames (with the scene at
//! rest, where the bundle requires it) the episode advances to the next subtask, or is
//! done after the last one.
use crate::bundle::Progression;

/// Where an episode is in its task's subtasks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub subtask: u32,
    /// Consecutive frames the current subtask's classifier fired.
    pub streak: u32,
    /// The last subtask completed.
    pub done: bool,
}

impl Progress {
    /// The progress a frame starts from when the caller pins it to `subtask`: unchanged
    /// when the episode is already there, otherwise that subtask from its start.
    pub fn pinned(self, subtask: Option<u32>) -> Self {
        match subtask {
            Some(s) if s != self.subtask => Self {
                subtask: s,
                streak: 0,
                done: false,
            },
            _ => self,
        }
    }
}

/// A bundle's progression rule over its stages.
#[derive(Debug, Clone, Copy)]
pub struct Rule {
    /// Consecutive confirmed frames that complete a subtask (at least 1).
    pub hold_frames: u32,
    /// A goal counts only with the scene at rest.
    pub require_rest: bool,
    /// Stage models in progression order.
    pub stages: usize,
}

impl Rule {
    pub fn new(p: &Progression, stages: usize) -> Self {
        Self {
            hold_frames: p.hold_frames.max(1),
            require_rest: p.require_rest,
            stages,
        }
    }
}

/// One frame's move through the subtasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Advance {
    /// The subtask the frame was scored with.
    pub subtask: u32,
    /// The frame completed that subtask.
    pub completed: bool,
    /// The episode's progress after the frame.
    pub after: Progress,
}

/// Advances `before` by one frame whose classifier said `goal`, with the scene at rest or
/// not. A done episode stays as it is.
pub fn advance(rule: &Rule, before: Progress, goal: bool, at_rest: bool) -> Advance {
    let mut s = before;
    let mut completed = false;
    if !s.done {
        let confirmed = goal && (at_rest || !rule.require_rest);
        s.streak = if confirmed { s.streak + 1 } else { 0 };
        if s.streak >= rule.hold_frames {
            completed = true;
            s.streak = 0;
            if (s.subtask as usize) + 1 < rule.stages {
                s.subtask += 1;
            } else {
                s.done = true;
            }
        }
    }
    Advance {
        subtask: before.subtask,
        completed,
        after: s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rule(hold_frames: u32, require_rest: bool, stages: usize) -> Rule {
        Rule::new(
            &Progression {
                hold_frames,
                require_rest,
            },
            stages,
        )
    }

    fn run(rule: &Rule, frames: &[(bool, bool)]) -> Vec<Advance> {
        let mut p = Progress::default();
        frames
            .iter()
            .map(|&(goal, rest)| {
                let a = advance(rule, p, goal, rest);
                p = a.after;
                a
            })
            .collect()
    }

    #[test]
    fn advances_after_hold_frames_consecutive_goals() {
        let out = run(
            &rule(2, true, 2),
            &[(true, true), (true, true), (true, true)],
        );
        assert_eq!(out[0].after.streak, 1);
        assert!(!out[0].completed);
        assert!(out[1].completed);
        assert_eq!(out[1].subtask, 0);
        assert_eq!(
            out[1].after,
            Progress {
                subtask: 1,
                streak: 0,
                done: false
            }
        );
        assert_eq!(out[2].subtask, 1);
        assert_eq!(out[2].after.streak, 1);
    }

    #[test]
    fn a_miss_resets_the_streak() {
        let out = run(
            &rule(2, true, 2),
            &[(true, true), (false, true), (true, true)],
        );
        assert_eq!(out[1].after.streak, 0);
        assert_eq!(out[2].after.streak, 1);
        assert!(out.iter().all(|a| !a.completed));
    }

    #[test]
    fn rest_is_required_only_where_the_rule_says() {
        let moving = [(true, false), (true, false)];
        assert!(run(&rule(2, true, 1), &moving).iter().all(|a| !a.completed));
        let out = run(&rule(2, false, 1), &moving);
        assert!(out[1].completed && out[1].after.done);
    }

    #[test]
    fn the_last_subtask_ends_the_task_and_done_stays() {
        let out = run(
            &rule(1, true, 1),
            &[(true, true), (true, true), (false, true)],
        );
        assert!(out[0].completed && out[0].after.done);
        assert!(!out[1].completed);
        assert_eq!(out[2].after, out[0].after);
    }

    #[test]
    fn hold_frames_is_at_least_one() {
        assert_eq!(rule(0, true, 1).hold_frames, 1);
    }

    #[test]
    fn pinning_restarts_only_another_subtask() {
        let p = Progress {
            subtask: 1,
            streak: 2,
            done: false,
        };
        assert_eq!(p.pinned(None), p);
        assert_eq!(p.pinned(Some(1)), p);
        assert_eq!(
            p.pinned(Some(0)),
            Progress {
                subtask: 0,
                streak: 0,
                done: false
            }
        );
    }
}
