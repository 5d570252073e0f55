//! The run's iceoryx2 service type: `ipc_threadsafe` with its events on a futex in the
//! listener's shared state instead of a Unix datagram socket.
//!
//! Every batch costs two notifications: an evaluator's outcome to the session thread that
//! waits for it, and the session's next batch to the evaluator. Over the socket each is a
//! `sendto`, and each wait a `poll` and a `recvfrom`, even when the other side is busy and
//! will look anyway. Here a notification is an atomic store, with a `FUTEX_WAKE` only
//! when the listener sleeps, and a wait is a `FUTEX_WAIT` with the wait's timeout (iceoryx2's
//! own semaphore events wait with a timeout by polling, which a 2-core machine cannot spare).
//!
//! The protocol is the classic one: a notifier sets the word, then wakes if anybody sleeps; a
//! waiter counts itself as a sleeper, then looks at the word, then sleeps only while it still
//! reads zero. Both sides use sequentially consistent operations, so either the notifier sees
//! the sleeper or the sleeper sees the word set. The word lives in the listener's
//! shared-memory state, which every notifier maps; a process that dies holds nothing (no lock),
//! so `kill -9` on either side leaves the word usable. The iceoryx2 state around the trigger
//! (the event bits and the pending/notified flag, `iceoryx2_cal::event::common`) is the same as
//! for the socket events.

use core::fmt::Debug;
use core::mem::MaybeUninit;
use core::ptr::NonNull;
use core::time::Duration;
use std::sync::atomic::{AtomicU32, Ordering};

use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_bb_lock_free::mpmc::counting_bit_set::RelocatableCountingBitSet;
use iceoryx2_bb_system_types::file_name::FileName;
use iceoryx2_bb_system_types::path::Path;
use iceoryx2_cal::dynamic_storage::DynamicStorage;
use iceoryx2_cal::event::common::EventImpl;
use iceoryx2_cal::event::event_state::EventState;
use iceoryx2_cal::event::trigger::{Configuration, HandlerInterface, State, WaiterInterface};
use iceoryx2_cal::event::{ListenerCreateError, ListenerWaitError, NotifierNotifyError, NotifierOpenError};
use iceoryx2_cal::named_concept::{NamedConceptPathHintRemoveError, NamedConceptRemoveError};
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::*;

/// The trigger's words in the listener's shared state.
#[derive(Debug)]
#[repr(C)]
pub struct FutexWord {
    /// 1 while a notification waits to be taken by the listener, else 0 (the futex word). A
    /// flag, not a count: a listener takes every notification at once.
    posted: AtomicU32,
    /// Listener threads inside (or about to enter) `FUTEX_WAIT`.
    sleepers: AtomicU32,
}

// SAFETY: two `u32` atomics, `repr(C)`, no pointers: valid in any process that maps them.
unsafe impl ZeroCopySend for FutexWord {}

impl FutexWord {
    /// Takes the notification; whether there was one.
    fn take(&self) -> bool {
        self.posted.swap(0, Ordering::SeqCst) != 0
    }

    /// `futex(2)` on `posted` with `op` and `value`, and the timeout of `FUTEX_WAIT` (`None`:
    /// no limit). Shared, not private: the other side is another process.
    fn futex(&self, op: libc::c_int, value: u32, timeout: Option<Duration>) -> Result<(), i32> {
        let spec = timeout.map(|left| libc::timespec {
            tv_sec: left.as_secs().min(libc::time_t::MAX as u64) as libc::time_t,
            tv_nsec: left.subsec_nanos() as libc::c_long,
        });
        let spec_ptr = spec.as_ref().map_or(std::ptr::null(), |s| s as *const libc::timespec);
        // SAFETY: `posted` is a live, aligned u32 in memory this process maps; FUTEX_WAIT only
        // reads it (and sleeps while it holds `value`), FUTEX_WAKE only wakes its sleepers;
        // `spec_ptr` is null or points to `spec`, alive for the call.
        let rc = unsafe { libc::syscall(libc::SYS_futex, self.posted.as_ptr(), op, value, spec_ptr, 0usize, 0u32) };
        if rc < 0 { Err(std::io::Error::last_os_error().raw_os_error().unwrap_or(0)) } else { Ok(()) }
    }

    /// Waits until a notification is there or `timeout` has passed (`None`: no limit), and
    /// takes it.
    fn wait(&self, timeout: Option<Duration>) -> Result<(), ListenerWaitError> {
        if self.take() {
            return Ok(());
        }
        let deadline = timeout.map(|t| std::time::Instant::now() + t);
        self.sleepers.fetch_add(1, Ordering::SeqCst);
        let outcome = loop {
            if self.take() {
                break Ok(());
            }
            let left = match deadline {
                Some(deadline) => match deadline.checked_duration_since(std::time::Instant::now()) {
                    Some(left) if !left.is_zero() => Some(left),
                    _ => break Ok(()),
                },
                None => None,
            };
            match self.futex(libc::FUTEX_WAIT, 0, left) {
                // Woken, the word was not 0 any more, or the time is up: look again.
                Ok(()) | Err(libc::EAGAIN) | Err(libc::ETIMEDOUT) => {}
                // A signal ends the wait, as it ended the socket's `poll` (the callers wait in
                // loops that look at what they wait for and at the stop flag).
                Err(libc::EINTR) => break Ok(()),
                Err(_) => break Err(ListenerWaitError::InternalFailure),
            }
        };
        self.sleepers.fetch_sub(1, Ordering::SeqCst);
        outcome
    }

    fn post(&self) -> Result<(), NotifierNotifyError> {
        self.posted.store(1, Ordering::SeqCst);
        if self.sleepers.load(Ordering::SeqCst) != 0 {
            // At most one sleeper: it takes the notification.
            self.futex(libc::FUTEX_WAKE, 1, None).map_err(|_| NotifierNotifyError::InternalFailure)?;
        }
        Ok(())
    }
}

/// Either side's hold on the word in the listener's shared state: the notifier's
/// ([`HandlerInterface`]) and the listener's ([`WaiterInterface`]). The iceoryx2 notifier or
/// listener that owns it also owns the storage that maps the word, so the word outlives it.
#[derive(Debug)]
pub struct FutexTrigger {
    word: NonNull<FutexWord>,
}

// SAFETY: the word is atomics only, and its mapping outlives the trigger (see the type).
unsafe impl Send for FutexTrigger {}
// SAFETY: as for `Send`.
unsafe impl Sync for FutexTrigger {}

impl Abandonable for FutexTrigger {
    unsafe fn abandon_in_place(_this: NonNull<Self>) {}
}

impl FutexTrigger {
    fn word(&self) -> &FutexWord {
        // SAFETY: see the type.
        unsafe { self.word.as_ref() }
    }
}

impl<E: EventState, S: DynamicStorage<State<E, FutexWord>>> HandlerInterface<E, FutexWord, S> for FutexTrigger {
    fn open(_name: &FileName, _config: &Configuration, word: &FutexWord) -> Result<Self, NotifierOpenError> {
        Ok(FutexTrigger { word: NonNull::from(word) })
    }

    fn notify(&self) -> Result<(), NotifierNotifyError> {
        self.word().post()
    }
}

impl<E: EventState, S: DynamicStorage<State<E, FutexWord>>> WaiterInterface<E, FutexWord, S> for FutexTrigger {
    const IS_FILE_DESCRIPTOR_BASED: bool = false;

    unsafe fn remove(_name: &FileName, _config: &Configuration) -> Result<bool, NamedConceptRemoveError> {
        // Nothing outside the shared state, which iceoryx2 removes with the storage.
        Ok(true)
    }

    fn remove_path_hint(_value: &Path) -> Result<(), NamedConceptPathHintRemoveError> {
        Ok(())
    }

    fn create(
        _name: &FileName,
        _config: &Configuration,
        word: &mut MaybeUninit<FutexWord>,
    ) -> Result<Self, ListenerCreateError> {
        let word = word.write(FutexWord { posted: AtomicU32::new(0), sleepers: AtomicU32::new(0) });
        Ok(FutexTrigger { word: NonNull::from(&*word) })
    }

    fn try_wait(&self) -> Result<(), ListenerWaitError> {
        self.word().take();
        Ok(())
    }

    fn timed_wait(&self, timeout: Duration) -> Result<(), ListenerWaitError> {
        self.word().wait(Some(timeout))
    }

    fn blocking_wait(&self) -> Result<(), ListenerWaitError> {
        self.word().wait(None)
    }

    fn empty_buffer(&self) -> Result<(), ListenerWaitError> {
        self.word().take();
        Ok(())
    }
}

type Storage = dynamic_storage::recommended::Ipc<State<RelocatableCountingBitSet, FutexWord>>;

/// Events whose trigger is a futex (see the module).
pub type FutexEvent = EventImpl<RelocatableCountingBitSet, FutexWord, Storage, FutexTrigger, FutexTrigger>;

/// `iceoryx2::service::ipc_threadsafe::Service` with [`FutexEvent`] events.
#[derive(Debug, Clone)]
pub struct Service {}

impl iceoryx2::service::Service for Service {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> = dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = FutexEvent;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = arc_sync_policy::mutex_protected::MutexProtected<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<Service> for Service {}
