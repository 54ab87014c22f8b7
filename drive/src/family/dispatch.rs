//! The one dispatch on a collection's family, and what the front ends hold without knowing it.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::AtomicBool;

use safeauto_pipeline::{DriveError, Mllm, PolicyConfig};
use safeauto_storage::Schema;

use super::bddx::Bddx;
use super::dataset::{prepare_as, DatasetFamily, Prepared};
use super::drivelm::DriveLm;
use super::outcome::Outcome;
use crate::drive::{supported, DriveOptions, DriveRequest, PromptResponse};
use crate::error::DriveServiceError;
use crate::policy::{save, PolicyTrainError, PolicyTrainProgress, PolicyTrainReport};
use crate::retrieve::{CollectionRetriever, Retriever};
use crate::rules::Family;

/// Work written once for any family, run for the family a schema names.
pub trait FamilyVisitor {
    type Output;
    fn visit<F: DatasetFamily>(self) -> Self::Output;
}

/// Runs `visitor` for `family`: the only place a family tag becomes its type.
pub fn visit_family<V: FamilyVisitor>(family: Family, visitor: V) -> V::Output {
    match family {
        Family::Bddx => visitor.visit::<Bddx>(),
        Family::DriveLm => visitor.visit::<DriveLm>(),
    }
}

/// Runs `visitor` for the family of a schema that can drive.
pub fn with_family<V: FamilyVisitor>(
    schema: &Schema,
    visitor: V,
) -> Result<V::Output, DriveServiceError> {
    Ok(visit_family(supported(schema)?, visitor))
}

type DriveResult = Result<Result<Outcome, Box<DriveError>>, DriveServiceError>;

/// A [`Prepared`] of a family the caller need not name.
trait AnyPrepared: std::fmt::Debug + Send + Sync {
    fn prompt(&self) -> Result<PromptResponse, DriveServiceError>;
    fn drive<'a>(
        &'a self,
        mllm: &'a dyn Mllm,
        options: &'a DriveOptions,
    ) -> Pin<Box<dyn Future<Output = DriveResult> + Send + 'a>>;
}

impl<F: DatasetFamily> AnyPrepared for Prepared<F> {
    fn prompt(&self) -> Result<PromptResponse, DriveServiceError> {
        Prepared::prompt(self)
    }

    fn drive<'a>(
        &'a self,
        mllm: &'a dyn Mllm,
        options: &'a DriveOptions,
    ) -> Pin<Box<dyn Future<Output = DriveResult> + Send + 'a>> {
        Box::pin(async move { Ok(Prepared::drive(self, mllm, options).await?.map(Into::into)) })
    }
}

/// A prepared situation of the collection's family.
#[derive(Debug)]
pub struct Preparation(Box<dyn AnyPrepared>);

impl Preparation {
    /// The conversation the MLLM would be asked (the `/prompt` answer).
    pub fn prompt(&self) -> Result<PromptResponse, DriveServiceError> {
        self.0.prompt()
    }

    /// Drives the prepared situation: the MLLM's answer verified by the family's MLN (and
    /// re-asked). The outer error is the service's; the inner one the drive's, with its trace.
    pub async fn drive(&self, mllm: &dyn Mllm, options: &DriveOptions) -> DriveResult {
        self.0.drive(mllm, options).await
    }
}

/// Retrieves for the request's situation by the collection's family (blocking: it scans).
pub fn prepare(
    retriever: &dyn Retriever,
    req: &DriveRequest,
) -> Result<Preparation, DriveServiceError> {
    struct Prepare<'a>(&'a dyn Retriever, &'a DriveRequest);
    impl FamilyVisitor for Prepare<'_> {
        type Output = Result<Preparation, DriveServiceError>;
        fn visit<F: DatasetFamily>(self) -> Self::Output {
            Ok(Preparation(Box::new(prepare_as::<F>(self.0, self.1)?)))
        }
    }
    with_family(retriever.schema(), Prepare(retriever, req))?
}

/// Trains the family's policy on the collection (BDD-X's also chooses its MLN weight for both
/// shipped rule sets) and saves it in the collection's models directory. `cancel` is looked at between experiences
/// while retrieving and between the networks' training stages.
pub fn train_policy(
    retriever: &CollectionRetriever,
    config: &PolicyConfig,
    progress: &mut dyn FnMut(PolicyTrainProgress),
    cancel: &AtomicBool,
) -> Result<PolicyTrainReport, PolicyTrainError> {
    struct Train<'a> {
        retriever: &'a CollectionRetriever,
        config: &'a PolicyConfig,
        progress: &'a mut dyn FnMut(PolicyTrainProgress),
        cancel: &'a AtomicBool,
    }
    impl FamilyVisitor for Train<'_> {
        type Output = Result<PolicyTrainReport, PolicyTrainError>;
        fn visit<F: DatasetFamily>(self) -> Self::Output {
            let (policy, trained) =
                F::train_policy(self.retriever, self.config, self.progress, self.cancel)?;
            save(self.retriever, &F::saved(policy), self.config, trained)
        }
    }
    let train = Train {
        retriever,
        config,
        progress,
        cancel,
    };
    with_family(retriever.schema(), train)?
}

/// The networks a training run fits, for progress bars: the final policy's and the folds'.
pub fn policy_networks(family: Family, config: &PolicyConfig) -> usize {
    struct Fits;
    impl FamilyVisitor for Fits {
        type Output = usize;
        fn visit<F: DatasetFamily>(self) -> usize {
            F::POLICY_FITS
        }
    }
    (visit_family(family, Fits) * config.ensemble * config.epochs).max(1)
}
