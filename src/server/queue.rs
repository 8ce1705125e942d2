//! The bounded request queue and the dynamic batcher in front of the model worker.
//!
//! Requests wait in a bounded channel; when it is full the caller is told at once (429). A batcher
//! task takes the first waiting request, gathers more of the same mode for up to `max_wait` or until
//! `max_batch`, drops those whose caller has gone, and hands the batch to the worker. The worker
//! channel holds one batch, so while the model is busy requests pile up and the next batch is fuller.

use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use super::error::ForecastError;
use super::input::ForecastInput;
use super::worker::{Batch, ChunkOutput, ForecastOutput, Job};

#[derive(Clone)]
pub(crate) struct Queue {
    tx: mpsc::Sender<Job>,
}

impl Queue {
    /// Starts the batcher; returns the queue and the receiving end for the worker.
    pub(crate) fn start(capacity: usize, max_batch: usize, max_wait: Duration) -> (Self, mpsc::Receiver<Batch>) {
        let (tx, rx) = mpsc::channel(capacity.max(1));
        let (batch_tx, batch_rx) = mpsc::channel(1);
        tokio::spawn(batch_loop(rx, batch_tx, max_batch.max(1), max_wait));
        (Self { tx }, batch_rx)
    }

    /// Requests waiting for the model.
    pub(crate) fn depth(&self) -> usize {
        self.tx.max_capacity() - self.tx.capacity()
    }

    /// Queues a request; `progress`, for a streaming request, receives its chunks as they are ready.
    pub(crate) fn submit(
        &self,
        input: ForecastInput,
        progress: Option<mpsc::UnboundedSender<ChunkOutput>>,
    ) -> Result<oneshot::Receiver<Result<ForecastOutput, ForecastError>>, ForecastError> {
        let (reply, rx) = oneshot::channel();
        match self.tx.try_send(Job {
            input,
            reply,
            progress,
            enqueued: Instant::now(),
        }) {
            Ok(()) => {
                metrics::gauge!("surgwam_queue_depth").set(self.depth() as f64);
                Ok(rx)
            }
            Err(mpsc::error::TrySendError::Full(_)) => Err(ForecastError::Overloaded),
            Err(mpsc::error::TrySendError::Closed(_)) => Err(ForecastError::WorkerStopped),
        }
    }
}

async fn batch_loop(mut rx: mpsc::Receiver<Job>, batch_tx: mpsc::Sender<Batch>, max_batch: usize, max_wait: Duration) {
    // A request of another mode that arrived while a batch was being gathered starts the next one.
    let mut carried: Option<Job> = None;
    loop {
        let first = match carried.take() {
            Some(job) => job,
            None => match rx.recv().await {
                Some(job) => job,
                None => return,
            },
        };
        let mode = first.input.options.mode;
        let mut batch = vec![first];
        let deadline = tokio::time::Instant::now() + max_wait;
        while batch.len() < max_batch {
            match tokio::time::timeout_at(deadline, rx.recv()).await {
                Ok(Some(job)) if job.input.options.mode == mode => batch.push(job),
                Ok(Some(job)) => {
                    carried = Some(job);
                    break;
                }
                Ok(None) | Err(_) => break,
            }
        }
        batch.retain(|job| !job.reply.is_closed());
        metrics::gauge!("surgwam_queue_depth").set((rx.max_capacity() - rx.capacity()) as f64);
        if batch.is_empty() {
            continue;
        }
        metrics::histogram!("surgwam_batch_size").record(batch.len() as f64);
        if batch_tx.send(batch).await.is_err() {
            return;
        }
    }
}
