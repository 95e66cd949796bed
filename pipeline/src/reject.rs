//! Poison input: what a stage does with a payload that fails its checks. Any bit pattern
//! is a valid payload in shared memory, so a buggy or foreign publisher can send a NaN
//! position, a phase code outside KI-GAN's table or a count beyond the capacity. A stage
//! rejects such a payload before it reaches the model or the scores, counts it under the
//! reason in its [`StageReport`] (`rejected`, `rejected_by`), logs the first rejection of
//! each reason with the service and the payload's recording, frame and sequence number
//! (later ones at debug level, so a flood does not drown the log), and goes on with the
//! next payload.

use std::fmt::Display;

use kigan_wire::msg::Header;

use crate::ipc::{Rejections, StageReport};

/// Why a stage rejected a payload: the counter of [`Rejections`] it goes to.
pub use kigan_wire::msg::Reason;

/// Counts a stage's rejections into its report and logs the first of each reason.
#[derive(Debug)]
pub struct Rejecter {
    /// The stage, for the log (`infer`, `assemble`, `metrics`).
    stage: &'static str,
    /// The payload type, for the log (`window`, `frame`, `prediction`).
    what: &'static str,
    logged: [bool; Reason::ALL.len()],
}

impl Rejecter {
    /// A rejecter for the `what` payloads (`window`, ...) of `stage`.
    pub fn new(stage: &'static str, what: &'static str) -> Rejecter {
        Rejecter {
            stage,
            what,
            logged: [false; Reason::ALL.len()],
        }
    }

    /// Counts `n` rejected payloads (the sum and the reason's counter of `report`) and
    /// logs it if it is the first of its reason. `service`: the input it came from;
    /// `header`: the payload's header as received (its fields are only printed).
    pub fn reject(
        &mut self,
        report: &mut StageReport,
        reason: Reason,
        n: u64,
        service: &str,
        header: &Header,
        error: &dyn Display,
    ) {
        report.rejected += n;
        *report.rejected_by.counter(reason) += n;
        self.log(reason, service, header, error);
    }

    /// [`Rejecter::reject`] for a stage whose counters are not a [`StageReport`].
    pub fn reject_into(
        &mut self,
        counters: &mut Rejections,
        reason: Reason,
        service: &str,
        header: &Header,
        error: &dyn Display,
    ) {
        *counters.counter(reason) += 1;
        self.log(reason, service, header, error);
    }

    fn log(&mut self, reason: Reason, service: &str, header: &Header, error: &dyn Display) {
        let first = &mut self.logged[reason as usize];
        if !*first {
            *first = true;
            tracing::warn!(
                service,
                recording = header.recording,
                frame = header.frame,
                seq = header.seq,
                reason = reason.name(),
                "{stage}: rejected a {what} payload: {error} (later ones of this kind are counted in rejected_by.{name}, not logged)",
                stage = self.stage,
                what = self.what,
                name = reason.name(),
            );
        } else {
            tracing::debug!(
                service,
                recording = header.recording,
                frame = header.frame,
                seq = header.seq,
                reason = reason.name(),
                "{stage}: rejected a {what} payload: {error}",
                stage = self.stage,
                what = self.what,
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::Stage;

    #[test]
    fn counters_follow_the_reasons() {
        let mut r = StageReport::new(Stage::Infer);
        let mut rej = Rejecter::new("infer", "window");
        let h = Header::new(3, 9, 40, 1, 0.0);
        rej.reject(&mut r, Reason::NonFinite, 1, "x/windows", &h, &"nan");
        rej.reject(&mut r, Reason::NonFinite, 1, "x/windows", &h, &"nan");
        rej.reject(&mut r, Reason::PhaseCode, 1, "x/windows", &h, &"phase");
        rej.reject(&mut r, Reason::ForecastFailed, 4, "x/windows", &h, &"model");
        assert_eq!(r.rejected, 7);
        assert_eq!(r.rejected_by.total(), 7);
        assert_eq!(
            (
                r.rejected_by.non_finite,
                r.rejected_by.phase_code,
                r.rejected_by.forecast_failed
            ),
            (2, 1, 4)
        );
        let mut c = Rejections::default();
        for reason in Reason::ALL {
            *c.counter(reason) += 1;
        }
        assert_eq!(
            c.total(),
            Reason::ALL.len() as u64,
            "every reason has its own counter"
        );
        let json = serde_json::to_value(c).unwrap();
        for reason in Reason::ALL {
            assert_eq!(json[reason.name()], 1, "{} in {json}", reason.name());
        }
    }
}
