// Whose sample a job is about: the patient's LIMS id and the sample's label, read once per
// id (a job carries patient_id and sample_id; an older server's only its biopsy).

import { get } from "./api.js";

const samples = new Map();
const patients = new Map();

function once(cache, key, read) {
  if (!cache.has(key)) {
    const p = read();
    cache.set(key, p);
    p.catch(() => cache.delete(key)); // a failed read is tried again next time
  }
  return cache.get(key);
}

/** {patient, sample} of a job, read through the job's ids (or its biopsy's sample). */
export async function namesOf(job, { signal } = {}) {
  let sampleId = job.sample_id;
  if (sampleId == null) sampleId = (await get(`biopsies/${job.biopsy_id}`, { signal })).sample_id;
  const sample = await once(samples, sampleId, () => get(`samples/${sampleId}`));
  const patientId = job.patient_id ?? sample.patient_id;
  const patient = await once(patients, patientId, () => get(`patients/${patientId}`));
  return { patient, sample };
}

/** "Patient PAT-1 · sample “left wing”". */
export const namesWords = ({ patient, sample }) =>
  `Patient ${patient.external_id} · sample “${sample.label}”`;
