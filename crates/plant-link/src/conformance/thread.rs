//! [`ThreadPlant`]: a [`PlantIo`] served by this crate ([`crate::serve`]) on a thread of
//! the test process. An adapter checks its I/O code against the contract this way with a
//! simulated fieldbus, before it ever meets the hardware.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use shield_protocol::node_config_with_prefix;

use super::{Contract, Exit, PlantUnderTest, RunningPlant};
use crate::driver::{PlantIo, RunOptions, serve};
use crate::end::PlantEndSettings;

/// A plant end built on this crate, run on a thread; `make` builds its [`PlantIo`] on that
/// thread (iceoryx2 ports and many device handles are not `Send`).
pub struct ThreadPlant<F> {
    /// Short name.
    pub name: String,
    /// The plant end's settings.
    pub settings: PlantEndSettings,
    /// Its loop's options.
    pub options: RunOptions,
    /// Builds the plant's I/O.
    pub make: Arc<F>,
}

impl<F> core::fmt::Debug for ThreadPlant<F> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("ThreadPlant")
            .field("name", &self.name)
            .field("settings", &self.settings)
            .field("options", &self.options)
            .finish_non_exhaustive()
    }
}

impl<F, P> ThreadPlant<F>
where
    F: Fn() -> P + Send + Sync + 'static,
    P: PlantIo,
{
    /// A thread plant named `name`.
    pub fn new(name: &str, settings: PlantEndSettings, options: RunOptions, make: F) -> Self {
        Self {
            name: name.to_owned(),
            settings,
            options,
            make: Arc::new(make),
        }
    }
}

impl<F, P> PlantUnderTest for ThreadPlant<F>
where
    F: Fn() -> P + Send + Sync + 'static,
    P: PlantIo,
{
    type Running = PlantThread;

    fn name(&self) -> String {
        self.name.clone()
    }

    fn contract(&self) -> Contract {
        super::contract_of(&self.settings, self.options.period_ns)
    }

    fn start(&self, tag: &str) -> std::io::Result<PlantThread> {
        let iox = node_config_with_prefix(tag)
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()))?;
        let stop = Arc::new(AtomicBool::new(false));
        let (settings, options, make) =
            (self.settings.clone(), self.options, Arc::clone(&self.make));
        let stop2 = Arc::clone(&stop);
        let handle = std::thread::Builder::new()
            .name(format!("plant-{}", self.name))
            .spawn(move || {
                let mut plant = make();
                match serve(&iox, settings, &mut plant, &options, &stop2) {
                    Ok(_) => Exit::Success,
                    Err(e) => Exit::Failure(e.to_string()),
                }
            })?;
        Ok(PlantThread {
            stop,
            handle: Some(handle),
            exit: None,
        })
    }
}

/// A started [`ThreadPlant`]; stopped when dropped.
#[derive(Debug)]
pub struct PlantThread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<Exit>>,
    exit: Option<Exit>,
}

impl PlantThread {
    fn join(&mut self) {
        if let Some(h) = self.handle.take() {
            self.exit = Some(
                h.join()
                    .unwrap_or_else(|_| Exit::Failure("the plant thread panicked".into())),
            );
        }
    }
}

impl RunningPlant for PlantThread {
    fn exit(&mut self) -> Option<Exit> {
        if self.handle.as_ref().is_some_and(JoinHandle::is_finished) {
            self.join();
        }
        self.exit.clone()
    }

    /// A thread cannot end like a crashed process: it stops at once and its ports close in
    /// order (a killed process is covered by [`super::ProcessPlant`]).
    fn kill(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.join();
    }

    fn stop(&mut self) -> Exit {
        self.stop.store(true, Ordering::Relaxed);
        let end = Instant::now() + Duration::from_secs(5);
        while self.handle.as_ref().is_some_and(|h| !h.is_finished()) && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(1));
        }
        if self.handle.as_ref().is_some_and(|h| !h.is_finished()) {
            return Exit::Failure("the plant thread did not stop within 5 s".into());
        }
        self.join();
        self.exit.clone().unwrap_or(Exit::Success)
    }
}

impl Drop for PlantThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.join();
    }
}
