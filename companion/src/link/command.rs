//! One COMMAND_LONG until its final COMMAND_ACK, as a pure state machine (MAVSDK's
//! `mavlink_command_sender` in small): the link's shell sends what it asks, waits until the
//! deadline it names or an ACK arrives, and asks again. A try that hears no ACK within the
//! timeout is sent again with `confirmation` counted up; IN_PROGRESS is not final.

use std::time::Duration;

use mavlink::dialects::common::*;

/// What the shell does next for a command.
#[derive(Debug, Clone, PartialEq)]
pub enum CommandStep {
    /// Send this try (the ACKs of earlier tries no longer count).
    Send(MavMessage),
    /// Wait for an ACK until this time since the link opened.
    WaitUntil(Duration),
    /// The autopilot's final answer.
    Done(MavResult),
    /// No final ACK after every try.
    TimedOut { tries: u32 },
}

/// One command in flight.
#[derive(Debug, Clone)]
pub struct CommandRetry {
    message: COMMAND_LONG_DATA,
    tries: u32,
    timeout: Duration,
    /// Tries sent so far.
    sent: u32,
    /// When the current try gives up.
    deadline: Option<Duration>,
}

impl CommandRetry {
    /// `command` with `params` to `target` (system, component), up to `tries` tries (at
    /// least one) of `timeout` each.
    pub fn new(
        command: MavCmd,
        params: [f32; 7],
        target: (u8, u8),
        tries: u32,
        timeout: Duration,
    ) -> Self {
        let [param1, param2, param3, param4, param5, param6, param7] = params;
        Self {
            message: COMMAND_LONG_DATA {
                target_system: target.0,
                target_component: target.1,
                command,
                confirmation: 0,
                param1,
                param2,
                param3,
                param4,
                param5,
                param6,
                param7,
            },
            tries: tries.max(1),
            timeout,
            sent: 0,
            deadline: None,
        }
    }

    /// The command.
    pub fn command(&self) -> MavCmd {
        self.message.command
    }

    /// The next step at `now` (since the link opened), given the newest ACK of this command
    /// since the last try was sent.
    pub fn poll(&mut self, now: Duration, ack: Option<MavResult>) -> CommandStep {
        if let Some(result) = ack.filter(|r| *r != MavResult::MAV_RESULT_IN_PROGRESS) {
            return CommandStep::Done(result);
        }
        match self.deadline {
            Some(deadline) if now < deadline => CommandStep::WaitUntil(deadline),
            _ if self.sent >= self.tries => CommandStep::TimedOut { tries: self.tries },
            _ => {
                if self.sent > 0 {
                    tracing::warn!(command = ?self.message.command, tries = self.sent, "no COMMAND_ACK yet");
                }
                self.message.confirmation = self.sent.min(255) as u8;
                self.sent += 1;
                self.deadline = Some(now + self.timeout);
                CommandStep::Send(MavMessage::COMMAND_LONG(self.message.clone()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ARM: MavCmd = MavCmd::MAV_CMD_COMPONENT_ARM_DISARM;

    fn ms(t: u64) -> Duration {
        Duration::from_millis(t)
    }

    fn confirmation(step: &CommandStep) -> u8 {
        match step {
            CommandStep::Send(MavMessage::COMMAND_LONG(c)) => c.confirmation,
            other => panic!("not a try: {other:?}"),
        }
    }

    #[test]
    fn a_silent_autopilot_gets_every_try_then_the_command_times_out() {
        let mut retry = CommandRetry::new(ARM, [1.0; 7], (1, 1), 3, ms(500));
        let first = retry.poll(ms(0), None);
        match &first {
            CommandStep::Send(MavMessage::COMMAND_LONG(c)) => {
                assert_eq!(
                    (c.target_system, c.target_component, c.command),
                    (1, 1, ARM)
                );
                assert_eq!(c.param1, 1.0);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(confirmation(&first), 0);
        assert_eq!(retry.poll(ms(499), None), CommandStep::WaitUntil(ms(500)));
        assert_eq!(confirmation(&retry.poll(ms(500), None)), 1);
        assert_eq!(confirmation(&retry.poll(ms(1_200), None)), 2);
        assert_eq!(
            retry.poll(ms(1_300), None),
            CommandStep::WaitUntil(ms(1_700))
        );
        assert_eq!(
            retry.poll(ms(1_700), None),
            CommandStep::TimedOut { tries: 3 }
        );
    }

    #[test]
    fn the_first_final_ack_ends_it_and_in_progress_keeps_waiting() {
        let mut retry = CommandRetry::new(ARM, [0.0; 7], (1, 1), 5, ms(500));
        assert_eq!(confirmation(&retry.poll(ms(0), None)), 0);
        let in_progress = Some(MavResult::MAV_RESULT_IN_PROGRESS);
        assert_eq!(
            retry.poll(ms(100), in_progress),
            CommandStep::WaitUntil(ms(500))
        );
        let rejected = Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
        assert_eq!(
            retry.poll(ms(200), rejected),
            CommandStep::Done(MavResult::MAV_RESULT_TEMPORARILY_REJECTED)
        );
    }

    #[test]
    fn zero_tries_still_sends_one() {
        let mut retry = CommandRetry::new(ARM, [0.0; 7], (1, 1), 0, ms(10));
        assert_eq!(confirmation(&retry.poll(ms(0), None)), 0);
        assert_eq!(retry.poll(ms(10), None), CommandStep::TimedOut { tries: 1 });
    }
}
